/* Level counts from oversampled ADC sums, on the reference board's calibration.
 *
 * count = bias + H / gain with H = (V - V_ZERO) / V_PER_M and V = sum * VREF / SUM_FULL,
 * in fixed point: count = bias + (sum - SUM0) * K / 4096 with K the counts per ADC step in
 * Q12 (uint32 throughout: sum * K stays below 2^32 for every channel).
 */
#include "mtboard.h"

#define Q 12
#define K_OF(gain) ((uint32_t)((MTB_VREF / MTB_SUM_FULL) / (MTB_SENSOR_V_PER_M * (gain)) * (1L << Q) + 0.5))
#define SUM_AT(v) ((v) * MTB_SUM_FULL / MTB_VREF)

static const uint32_t K[3] = {K_OF(MTB_GAIN1), K_OF(MTB_GAIN2), K_OF(MTB_GAIN3)};
static const int32_t BIAS[3] = {MTB_BIAS1, MTB_BIAS2, MTB_BIAS3};
/* SUM0 * K, the product at an empty tank, rounded */
#define OFF_OF(i) ((uint32_t)(SUM_AT(MTB_SENSOR_V_ZERO) * K_OF(MTB_GAIN##i) + 0.5))
static const uint32_t OFF[3] = {OFF_OF(1), OFF_OF(2), OFF_OF(3)};
/* the sums whose voltage is within SENSOR_V_MIN..SENSOR_V_MAX: the least at or above the
 * lower bound (rounded up) and the greatest at or below the upper one (rounded down); a
 * sum rounded to the nearest took a voltage just outside the range for a live sensor */
#define FLOOR_U16(x) ((uint16_t)(x))
#define CEIL_U16(x) ((uint16_t)(FLOOR_U16(x) + (FLOOR_U16(x) < (x))))
static const uint16_t SUM_MIN = CEIL_U16(SUM_AT(MTB_SENSOR_V_MIN));
static const uint16_t SUM_MAX = FLOOR_U16(SUM_AT(MTB_SENSOR_V_MAX));

uint32_t mtb_count(uint8_t channel, uint16_t sum) {
    if (sum < SUM_MIN || sum > SUM_MAX) return 0; /* broken wire or shorted sensor */
    const uint32_t prod = (uint32_t)sum * K[channel];
    int32_t c;
    if (prod >= OFF[channel])
        c = BIAS[channel] + (int32_t)((prod - OFF[channel] + (1UL << (Q - 1))) >> Q);
    else
        c = BIAS[channel] - (int32_t)((OFF[channel] - prod + (1UL << (Q - 1))) >> Q);
    if (c < 1) c = 1; /* 0 is reserved for a dead sensor */
    if (c > MTB_COUNT_MAX) c = MTB_COUNT_MAX;
    return (uint32_t)c;
}
