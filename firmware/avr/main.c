/* The ATmega2560 (Arduino Mega 2560) HAL and main loop of the MT-BOARD firmware.
 *
 * Pins (Arduino names):      UART0 RX0/TX0 (D0/D1, the USB serial port) at 115200 8N1
 *   A0, A1, A2 (PF0..PF2)    level sensors 1..3, 0.5-4.5 V, against AVCC
 *   D11 (PB5, OC1A)          pump control voltage as PWM (976 Hz, 16383 steps) to the
 *                            driver stage's filter; low while the pump is off
 *   D10 (PB4)                pump driver enable, high only while the pump runs
 *   D22 (PA0)                overflow switch, normally closed to GND (internal pull-up):
 *                            open (high) = overflow or a broken wire
 *   D13 (PB7, the LED)       lit while the watchdog is tripped
 * Timer0 ticks at 2 kHz: the millisecond clock, and each tick starts one ADC conversion
 * (16 per channel summed: all three levels anew every 24 ms, which is plenty for tanks
 * whose time constants are tens of seconds, and leaves the chip asleep most of the time).
 * The hardware watchdog resets a hung chip (the pump is off at reset).
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "../core/mtboard.h"

#define BAUD_UBRR 16 /* 115200 at 16 MHz with U2X0 */
#define PWM_TOP (MTB_DUTY_MAX - 1) /* OCR1A + 1 of TOP + 1 cycles high: duty / 16383 */
#define RX_SIZE 64 /* a power of two */

static volatile uint32_t half_ms; /* Timer0 ticks */
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint16_t adc_sums[3];
static volatile uint8_t adc_channel, adc_count;
static volatile uint16_t adc_acc;

/* The chip comes out of a watchdog reset with the watchdog still running: stop it first. */
void early_wdt_off(void) __attribute__((naked, used, section(".init3")));
void early_wdt_off(void) {
    MCUSR = 0;
    wdt_disable();
}

ISR(TIMER0_COMPA_vect) {
    half_ms++;
    ADCSRA |= _BV(ADSC);
}

ISR(USART0_RX_vect) {
    const uint8_t b = UDR0;
    const uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next != rx_tail) { /* a full buffer drops the byte: the host's retry recovers */
        rx_buf[rx_head] = b;
        rx_head = next;
    }
}

ISR(ADC_vect) {
    adc_acc += ADC;
    if (++adc_count == MTB_OVERSAMPLE) {
        adc_sums[adc_channel] = adc_acc;
        adc_acc = 0;
        adc_count = 0;
        adc_channel = (uint8_t)((adc_channel + 1) % 3);
        ADMUX = (uint8_t)(_BV(REFS0) | adc_channel);
    }
}

void hal_read_inputs(mtb_inputs *in) {
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        for (uint8_t i = 0; i < 3; i++) in->sum[i] = adc_sums[i];
    }
    in->overflow = (PINA & _BV(PA0)) != 0;
}

void hal_pump(uint16_t duty, bool on) {
    if (on && duty > 0 && duty < MTB_DUTY_MAX) {
        /* OCR1A is double-buffered in fast PWM: only the last write reaches the pin. It is
         * written twice because simavr 1.6 misses a 16-bit write whose low byte is unchanged. */
        OCR1A = duty;
        OCR1A = duty - 1;
        TCCR1A |= _BV(COM1A1);
    } else {
        TCCR1A &= (uint8_t)~_BV(COM1A1); /* the pin leaves the timer and reads its PORT bit */
    }
    if (on && duty == MTB_DUTY_MAX) PORTB |= _BV(PB5); /* 1 V: constantly high */
    else PORTB &= (uint8_t)~_BV(PB5);
    if (on) PORTB |= _BV(PB4);
    else PORTB &= (uint8_t)~_BV(PB4);
}

void hal_send(const uint8_t *frame, uint8_t n) {
    for (uint8_t i = 0; i < n; i++) {
        while (!(UCSR0A & _BV(UDRE0))) {
        }
        UDR0 = frame[i];
    }
}

void hal_trip_lamp(bool on) {
    if (on) PORTB |= _BV(PB7);
    else PORTB &= (uint8_t)~_BV(PB7);
}

/* Fill every channel's sum once before the first request can come (about 5 ms), so that a
 * board just out of reset never reports a sensor fault it does not have. */
static void first_samples(void) {
    ADCSRA = _BV(ADEN) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);
    for (uint8_t ch = 0; ch < 3; ch++) {
        ADMUX = (uint8_t)(_BV(REFS0) | ch);
        uint16_t acc = 0;
        for (uint8_t i = 0; i < MTB_OVERSAMPLE; i++) {
            ADCSRA |= _BV(ADSC);
            while (ADCSRA & _BV(ADSC)) {
            }
            acc += ADC;
        }
        adc_sums[ch] = acc;
    }
}

static void init_io(void) {
    DDRB |= _BV(PB4) | _BV(PB5) | _BV(PB7);
    PORTB &= (uint8_t)~(_BV(PB4) | _BV(PB5) | _BV(PB7));
    DDRA &= (uint8_t)~_BV(PA0);
    PORTA |= _BV(PA0); /* pull-up: an open switch or a cut wire reads as overflow */
    /* Timer0: CTC at 2 kHz */
    TCCR0A = _BV(WGM01);
    TCCR0B = _BV(CS01) | _BV(CS00);
    OCR0A = 124; /* after the mode bits: a simulator takes the compare value in the mode set */
    TIMSK0 = _BV(OCIE0A);
    /* Timer1: fast PWM, TOP = ICR1, no prescaler, OC1A disconnected until the pump runs */
    TCCR1A = _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    ICR1 = PWM_TOP;
    /* UART0 115200 8N1 */
    UCSR0A = _BV(U2X0);
    UBRR0 = BAUD_UBRR;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    /* ADC: AVCC reference, clock / 128, channel 0 first, digital inputs of A0-A2 off */
    DIDR0 = _BV(ADC0D) | _BV(ADC1D) | _BV(ADC2D);
    first_samples();
    ADMUX = _BV(REFS0);
    ADCSRA = _BV(ADEN) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);
}

static uint32_t now_ms(void) {
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = half_ms; }
    return t >> 1;
}

int main(void) {
    static mtb_board board;
    init_io();
    mtb_init(&board);
    wdt_enable(WDTO_60MS);
    set_sleep_mode(SLEEP_MODE_IDLE);
    sei();
    for (;;) {
        wdt_reset();
        while (rx_tail != rx_head) {
            const uint8_t b = rx_buf[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1) & (RX_SIZE - 1));
            mtb_rx(&board, b, now_ms());
        }
        mtb_poll(&board, now_ms());
        cli();
        if (rx_tail == rx_head) { /* sleep until the next interrupt (a byte, the tick, the ADC) */
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
