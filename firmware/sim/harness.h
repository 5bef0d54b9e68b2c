/* The simavr harness of the MT-BOARD firmware: shared state and the trace (bridge.c). */
#ifndef MTB_HARNESS_H
#define MTB_HARNESS_H

#include <stdbool.h>
#include <stdint.h>
#include <stdio.h>

#include "config.h" /* plant_fmu/src: ModelData */

typedef struct {
    ModelData model;           /* the plant: parameters and levels */
    double period;             /* plant step (s) */
    int substeps;
    double overflow_level;     /* the switch opens at any level at or above this (m) */
    double pump_v;             /* the pump's voltage over the last plant step (V) */
    double wall0;              /* monotonic seconds at the start */
    double sim_t;              /* simulated seconds */
    FILE *trace;               /* NULL: no trace */
    /* the two directions of the serial line, as frames (for the trace) */
    uint8_t req[8], req_len, req_need;
    uint8_t rep[16], rep_len, rep_need;
    bool lamp, enable;
    unsigned watchdog_ms;      /* as the host last set it */
    double last_set_t;         /* simulated time of the last SET or SET_READ (s) */
} sim_state;

double wall_now(void);
/* One JSON line: {"wall":..,"t":..,"kind":KIND,<fields>} where fields is "" or `"k": v, ...`. */
void trace_line(sim_state *s, const char *kind, const char *fmt, ...)
    __attribute__((format(printf, 3, 4)));
/* Bytes the host sent (requests) and bytes the board sent (replies), traced as frames. */
void trace_host_bytes(sim_state *s, const uint8_t *p, int n);
/* ... the board's bytes: true when b completed a reply frame */
bool trace_board_byte(sim_state *s, uint8_t b);
/* Trace the reply frame just completed (a DATA reply as a sample, an ERROR reply). */
void trace_reply(sim_state *s);

#endif
