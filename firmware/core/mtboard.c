/* MT-BOARD protocol 1.1: the board's state machine (see mtboard.h). */
#include "mtboard.h"

#include <stddef.h>

int8_t mtb_request_data_len(uint8_t code) {
    switch (code) {
        case MTB_REQ_IDENT: case MTB_REQ_READ: case MTB_REQ_STOP: case MTB_REQ_INFO: return 0;
        case MTB_REQ_SET: case MTB_REQ_SET_READ: return 3;
        case MTB_REQ_WATCHDOG: return 2;
        default: return -1;
    }
}

static uint8_t checksum(const uint8_t *p, uint8_t n) {
    uint8_t s = 0;
    for (uint8_t i = 0; i < n; i++) s = (uint8_t)(s + p[i]);
    return s & 0x7F;
}

/* Close a frame of n bytes (code and data) with its checksum and send it. */
static void send_frame(uint8_t *f, uint8_t n) {
    f[n] = checksum(f, n);
    hal_send(f, (uint8_t)(n + 1));
}

static void send_byte_reply(uint8_t code, uint8_t value) {
    uint8_t f[3] = {code, value, 0};
    send_frame(f, 2);
}

static void put_u7(uint8_t *p, uint32_t n, uint8_t nbytes) {
    for (uint8_t i = 0; i < nbytes; i++) p[nbytes - 1 - i] = (uint8_t)((n >> (7 * i)) & 0x7F);
}

/* Make the pump output follow enable, duty and the overflow switch. */
static void apply(mtb_board *b, bool overflow) {
    const bool on = b->enable && !overflow;
    const uint16_t duty = on ? b->duty : 0;
    if (on != b->out_on || duty != b->out_duty) {
        b->out_on = on;
        b->out_duty = duty;
        hal_pump(duty, on);
    }
}

void mtb_init(mtb_board *b) {
    b->len = b->need = 0;
    b->duty = 0;
    b->enable = false;
    b->tripped = false;
    b->watchdog_ms = 0;
    b->last_set_ms = 0;
    b->seq = 0;
    b->out_on = false;
    b->out_duty = 0;
    hal_pump(0, false);
    hal_trip_lamp(false);
}

uint8_t mtb_status(const mtb_board *b, const mtb_inputs *in) {
    uint8_t st = 0;
    if (b->enable) st |= MTB_ST_PUMP;
    if (b->tripped) st |= MTB_ST_WATCHDOG;
    if (in->overflow) st |= MTB_ST_OVERFLOW;
    for (uint8_t i = 0; i < 3; i++)
        if (mtb_count(i, in->sum[i]) == 0) st |= MTB_ST_SENSOR;
    return st;
}

static void send_data(mtb_board *b, const mtb_inputs *in) {
    uint8_t f[MTB_MAX_REPLY];
    f[0] = MTB_REP_DATA;
    put_u7(f + 1, b->seq, 2);
    for (uint8_t i = 0; i < 3; i++) put_u7(f + 3 + 3 * i, mtb_count(i, in->sum[i]), 3);
    put_u7(f + 12, b->duty, 2);
    f[14] = mtb_status(b, in);
    send_frame(f, 15);
    b->seq = (uint16_t)((b->seq + 1) % MTB_SEQ_MODULO);
}

static void send_ident(void) {
    uint8_t f[9] = {MTB_REP_IDENT, 'M', 'T', 'A', 'N', 'K', MTB_PROTOCOL_MAJOR, MTB_PROTOCOL_MINOR, 0};
    send_frame(f, 8);
}

static void send_info(void) {
    uint8_t f[6] = {MTB_REP_INFO, 0, 0, 0, 0, 0}; /* a real-time board: not lock-step, period 0 */
    send_frame(f, 5);
}

/* Carry out one whole, checked request frame. */
static void execute(mtb_board *b, const uint8_t *f, uint32_t now_ms) {
    mtb_inputs in;
    hal_read_inputs(&in);
    const uint8_t code = f[0];
    if (code == MTB_REQ_SET || code == MTB_REQ_SET_READ) {
        b->duty = (uint16_t)(((uint16_t)f[1] << 7) | f[2]);
        b->enable = (f[3] & 0x01) != 0;
        b->last_set_ms = now_ms;
        if (b->tripped) { /* the lamp's port is touched only when it changes */
            b->tripped = false;
            hal_trip_lamp(false);
        }
    } else if (code == MTB_REQ_STOP) {
        b->duty = 0;
        b->enable = false;
    } else if (code == MTB_REQ_WATCHDOG) {
        b->watchdog_ms = (uint16_t)(((uint16_t)f[1] << 7) | f[2]);
        b->last_set_ms = now_ms;
    }
    apply(b, in.overflow); /* the new duty is applied before the sample of SET_READ */
    switch (code) {
        case MTB_REQ_IDENT: send_ident(); break;
        case MTB_REQ_INFO: send_info(); break;
        case MTB_REQ_READ: case MTB_REQ_SET_READ: send_data(b, &in); break;
        default: send_byte_reply(MTB_REP_ACK, mtb_status(b, &in)); break;
    }
}

void mtb_rx(mtb_board *b, uint8_t byte, uint32_t now_ms) {
    if (byte & 0x80) {
        /* a code byte: it drops any partial frame and starts a new one */
        const int8_t n = mtb_request_data_len(byte);
        b->len = 0;
        if (n < 0) {
            send_byte_reply(MTB_REP_ERROR, MTB_ERR_UNKNOWN);
            return;
        }
        b->need = (uint8_t)(n + 2);
    } else if (b->len == 0) {
        return; /* a data byte outside any frame */
    }
    b->buf[b->len++] = byte;
    if (b->len < b->need) return;
    b->len = 0;
    if (checksum(b->buf, (uint8_t)(b->need - 1)) != b->buf[b->need - 1]) {
        send_byte_reply(MTB_REP_ERROR, MTB_ERR_CHECKSUM);
        return;
    }
    execute(b, b->buf, now_ms);
}

void mtb_poll(mtb_board *b, uint32_t now_ms) {
    mtb_inputs in;
    hal_read_inputs(&in);
    if (b->watchdog_ms && b->enable && (uint32_t)(now_ms - b->last_set_ms) > b->watchdog_ms) {
        b->enable = false;
        b->duty = 0;
        b->tripped = true;
        apply(b, in.overflow); /* the pump off first, then the lamp */
        hal_trip_lamp(true);
        return;
    }
    apply(b, in.overflow);
}
