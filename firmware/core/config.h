/* Board constants: the protocol's numbers and the analog front end of the reference board.
 *
 * The calibration is the reference board's (the protocol page): a level H metres is reported
 * as count = bias + H / gain. The level sensors are ratiometric 0.5-4.5 V pressure
 * transducers (0.5 V at an empty tank, SENSOR_V_PER_M volts per metre above it), read by
 * the 10-bit ADC against AVCC = 5 V. A voltage outside SENSOR_V_MIN..SENSOR_V_MAX is a
 * broken wire or a shorted sensor: the channel reads count 0 (status bit 3).
 * Every number can be overridden with -D at build time.
 */
#ifndef MTB_CONFIG_H
#define MTB_CONFIG_H

#define MTB_PROTOCOL_MAJOR 1
#define MTB_PROTOCOL_MINOR 1

#ifndef MTB_GAIN1
#define MTB_GAIN1 1.00e-6 /* m per count */
#endif
#ifndef MTB_GAIN2
#define MTB_GAIN2 1.10e-6
#endif
#ifndef MTB_GAIN3
#define MTB_GAIN3 0.95e-6
#endif
#ifndef MTB_BIAS1
#define MTB_BIAS1 100000L /* counts */
#endif
#ifndef MTB_BIAS2
#define MTB_BIAS2 120000L
#endif
#ifndef MTB_BIAS3
#define MTB_BIAS3 90000L
#endif

/* ADC reference (V), samples summed per reading (16 x 10 bit = a 14-bit sum) */
#ifndef MTB_VREF
#define MTB_VREF 5.0
#endif
#define MTB_OVERSAMPLE 16
#define MTB_SUM_FULL (MTB_OVERSAMPLE * 1024L) /* the sum at VREF */

/* the transducer: V = SENSOR_V_ZERO + SENSOR_V_PER_M * H */
#ifndef MTB_SENSOR_V_ZERO
#define MTB_SENSOR_V_ZERO 0.5
#endif
#ifndef MTB_SENSOR_V_PER_M
#define MTB_SENSOR_V_PER_M 10.0
#endif
#ifndef MTB_SENSOR_V_MIN
#define MTB_SENSOR_V_MIN 0.25
#endif
#ifndef MTB_SENSOR_V_MAX
#define MTB_SENSOR_V_MAX 4.75
#endif

#endif
