/* MT-BOARD protocol 1.1, the board's side: framing, requests, replies, watchdog, status.
 *
 * Portable C with no hardware in it. The core hears bytes (mtb_rx) and the clock
 * (mtb_poll), reads its inputs and drives its outputs through the HAL below, which each
 * target (the ATmega2560, the host build) implements.
 */
#ifndef MTB_MTBOARD_H
#define MTB_MTBOARD_H

#include <stdbool.h>
#include <stdint.h>

#include "config.h"

enum {
    MTB_REQ_IDENT = 0x80, MTB_REQ_SET = 0x81, MTB_REQ_READ = 0x82, MTB_REQ_SET_READ = 0x83,
    MTB_REQ_STOP = 0x84, MTB_REQ_WATCHDOG = 0x85, MTB_REQ_INFO = 0x86
};
enum { MTB_REP_IDENT = 0x80, MTB_REP_ACK = 0x81, MTB_REP_DATA = 0x82, MTB_REP_INFO = 0x86,
       MTB_REP_ERROR = 0xFF };
enum { MTB_ERR_CHECKSUM = 1, MTB_ERR_UNKNOWN = 2, MTB_ERR_RANGE = 3 };
enum { MTB_ST_PUMP = 0x01, MTB_ST_WATCHDOG = 0x02, MTB_ST_OVERFLOW = 0x04, MTB_ST_SENSOR = 0x08 };

#define MTB_DUTY_MAX 16383u
#define MTB_COUNT_MAX 2097151L
#define MTB_SEQ_MODULO 16384u
#define MTB_MAX_REQUEST 5 /* SET and SET_READ: code, 3 data bytes, checksum */
#define MTB_MAX_REPLY 16  /* DATA */

/* What the HAL samples: the oversampled ADC sum of each level channel and the switch. */
typedef struct {
    uint16_t sum[3];
    bool overflow; /* the overflow switch is open (a level at the top, or a broken wire) */
} mtb_inputs;

/* ---- the HAL: each target provides these ---- */
void hal_read_inputs(mtb_inputs *in);
/* Drive the pump: duty 0..16383 of 1 V when on, the output low and the driver disabled
 * when off. */
void hal_pump(uint16_t duty, bool on);
/* Send one whole reply frame. */
void hal_send(const uint8_t *frame, uint8_t n);
/* The watchdog-tripped lamp (on until the next SET or SET_READ). */
void hal_trip_lamp(bool on);

typedef struct {
    uint8_t buf[MTB_MAX_REQUEST];
    uint8_t len, need;     /* frame in progress: bytes held, bytes it needs */
    uint16_t duty;         /* as last set */
    bool enable;           /* as last set */
    bool tripped;          /* status bit 1 */
    bool out_on;           /* what the pump output is doing */
    uint16_t out_duty;
    uint16_t watchdog_ms;  /* 0 = off */
    uint32_t last_set_ms;  /* when the last SET, SET_READ or WATCHDOG came */
    uint16_t seq;          /* DATA replies sent, modulo 16384 */
} mtb_board;

/* Pump off, watchdog off, sequence 0: the state at reset. */
void mtb_init(mtb_board *b);
/* One byte from the host at time now_ms; answers a completed request through hal_send. */
void mtb_rx(mtb_board *b, uint8_t byte, uint32_t now_ms);
/* Run the watchdog and the overflow interlock; call often (at least every millisecond). */
void mtb_poll(mtb_board *b, uint32_t now_ms);
/* The status byte now. */
uint8_t mtb_status(const mtb_board *b, const mtb_inputs *in);

/* Level count of one channel (0..2) from its oversampled ADC sum: 0 for a dead sensor. */
uint32_t mtb_count(uint8_t channel, uint16_t sum);

/* The data length of request code `code` (without code and checksum), -1 if unknown. */
int8_t mtb_request_data_len(uint8_t code);

#endif
