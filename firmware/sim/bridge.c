/* The harness's trace: JSON lines of the requests the board heard, the samples it sent
 * (with the plant's true levels) and its events, in the Python emulator's format. */
#include <stdarg.h>
#include <string.h>
#include <time.h>

#include "harness.h"

double wall_now(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

void trace_line(sim_state *s, const char *kind, const char *fmt, ...) {
    if (s->trace == NULL) return;
    char fields[512] = "";
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(fields, sizeof fields, fmt, ap);
    va_end(ap);
    fprintf(s->trace, "{\"wall\": %.6f, \"t\": %.6f, \"kind\": \"%s\"%s%s}\n",
            wall_now() - s->wall0, s->sim_t, kind, fields[0] ? ", " : "", fields);
    fflush(s->trace);
}

static int request_len(uint8_t code) {
    switch (code) {
        case 0x80: case 0x82: case 0x84: case 0x86: return 2;
        case 0x81: case 0x83: return 5;
        case 0x85: return 4;
        default: return -1;
    }
}

static int reply_len(uint8_t code) {
    switch (code) {
        case 0x80: return 9;
        case 0x81: case 0xFF: return 3;
        case 0x82: return 16;
        case 0x86: return 6;
        default: return -1;
    }
}

static bool checksum_ok(const uint8_t *f, int n) {
    unsigned sum = 0;
    for (int i = 0; i < n - 1; i++) sum += f[i];
    return (sum & 0x7F) == f[n - 1];
}

static const char *const REQUEST_NAMES[] = {"IDENT", "SET", "READ", "SET_READ", "STOP", "WATCHDOG",
                                            "INFO"};

static void trace_request(sim_state *s, const uint8_t *f, int n) {
    if (!checksum_ok(f, n)) {
        trace_line(s, "rejected", "\"reason\": \"BAD_CHECKSUM\", \"raw\": \"%02x\"", f[0]);
        return;
    }
    const char *name = REQUEST_NAMES[f[0] - 0x80];
    const unsigned v14 = n >= 4 ? ((unsigned)f[1] << 7) | f[2] : 0;
    if (f[0] == 0x81 || f[0] == 0x83) s->last_set_t = s->sim_t;
    if (f[0] == 0x85) s->watchdog_ms = v14;
    if (f[0] == 0x81 || f[0] == 0x83)
        trace_line(s, "request", "\"name\": \"%s\", \"duty\": %u, \"enable\": %s", name, v14,
                   (f[3] & 1) ? "true" : "false");
    else if (f[0] == 0x85)
        trace_line(s, "request", "\"name\": \"%s\", \"timeout_ms\": %u", name, v14);
    else
        trace_line(s, "request", "\"name\": \"%s\"", name);
}

void trace_host_bytes(sim_state *s, const uint8_t *p, int n) {
    for (int i = 0; i < n; i++) {
        const uint8_t b = p[i];
        if (b & 0x80) {
            s->req_len = 0;
            const int need = request_len(b);
            if (need < 0) {
                trace_line(s, "rejected", "\"reason\": \"UNKNOWN_CODE\", \"raw\": \"%02x\"", b);
                continue;
            }
            s->req_need = (uint8_t)need;
        } else if (s->req_len == 0) {
            continue;
        }
        s->req[s->req_len++] = b;
        if (s->req_len == s->req_need) {
            trace_request(s, s->req, s->req_len);
            s->req_len = 0;
        }
    }
}

static uint32_t u7(const uint8_t *p, int n) {
    uint32_t v = 0;
    for (int i = 0; i < n; i++) v = (v << 7) | p[i];
    return v;
}

static void trace_sample(sim_state *s, const uint8_t *f) {
    const double *h = s->model.h;
    trace_line(s, "sample",
               "\"seq\": %u, \"h\": [%.9g, %.9g, %.9g], \"counts\": [%u, %u, %u], \"duty\": %u, "
               "\"status\": %u, \"pump_v\": %.6f",
               u7(f + 1, 2), h[0], h[1], h[2], u7(f + 3, 3), u7(f + 6, 3), u7(f + 9, 3),
               u7(f + 12, 2), f[14], s->pump_v);
}

bool trace_board_byte(sim_state *s, uint8_t b) {
    if (b & 0x80) {
        const int need = reply_len(b);
        s->rep_len = 0;
        if (need < 0) return false;
        s->rep_need = (uint8_t)need;
    } else if (s->rep_len == 0) {
        return false;
    }
    s->rep[s->rep_len++] = b;
    if (s->rep_len < s->rep_need) return false;
    s->rep_len = 0;
    return true;
}

void trace_reply(sim_state *s) {
    if (s->rep[0] == 0x82 && checksum_ok(s->rep, 16)) trace_sample(s, s->rep);
    if (s->rep[0] == 0xFF) trace_line(s, "error_reply", "\"error\": %u", s->rep[1]);
}
