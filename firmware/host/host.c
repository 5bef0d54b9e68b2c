/* The host HAL: the portable core as a shared library, for the property tests.
 *
 * The inputs are set by the caller (fw_set_inputs), the pump output and the lamp are kept
 * for it to read (fw_pump, fw_lamp), and replies are collected into the caller's buffer
 * during fw_feed.
 */
#include <string.h>

#include "../core/mtboard.h"

static mtb_board board;
static mtb_inputs inputs;
static uint16_t pump_duty;
static bool pump_on, lamp;
static uint8_t *out_buf;
static int out_len, out_cap;

void hal_read_inputs(mtb_inputs *in) { *in = inputs; }

void hal_pump(uint16_t duty, bool on) {
    pump_duty = duty;
    pump_on = on;
}

void hal_send(const uint8_t *frame, uint8_t n) {
    for (uint8_t i = 0; i < n; i++) {
        if (out_len < out_cap) out_buf[out_len] = frame[i];
        out_len++; /* counted even past the buffer, so that the caller sees the overrun */
    }
}

void hal_trip_lamp(bool on) { lamp = on; }

/* Power-on reset with the given inputs. */
void fw_reset(void) { mtb_init(&board); }

void fw_set_inputs(uint16_t s1, uint16_t s2, uint16_t s3, int overflow) {
    inputs.sum[0] = s1;
    inputs.sum[1] = s2;
    inputs.sum[2] = s3;
    inputs.overflow = overflow != 0;
}

/* Feed n bytes at time now_ms; the replies go to out (cap bytes); returns their length. */
int fw_feed(const uint8_t *in, int n, uint32_t now_ms, uint8_t *out, int cap) {
    out_buf = out;
    out_cap = cap;
    out_len = 0;
    for (int i = 0; i < n; i++) mtb_rx(&board, in[i], now_ms);
    return out_len;
}

void fw_poll(uint32_t now_ms) { mtb_poll(&board, now_ms); }

/* The pump output: its duty (0 while off); *on says whether the driver is enabled. */
int fw_pump(int *on) {
    *on = pump_on;
    return pump_duty;
}

int fw_lamp(void) { return lamp; }

uint32_t fw_count(int channel, uint16_t sum) { return mtb_count((uint8_t)channel, sum); }
