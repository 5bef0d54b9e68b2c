/* The MT-BOARD firmware's ELF on simavr's ATmega2560, wired to a simulated rig, in real time.
 *
 *   mtboard-sim --elf ELF --fd N [--trace FILE] [--period S] [--substeps N]
 *               [--overflow-level M] [--levels H1,H2,H3] [--seed N] [--priority P]
 *               [--hold-levels 0|1]
 *               [--param NAME=VALUE]...
 *
 * UART0 is bridged to file descriptor N (the master of a pty the caller made); the ADC
 * inputs A0-A2 get the sensors' voltages (firmware/core/config.h's transfer, with a little
 * seeded noise, as a real transducer has) of the levels of the project's C plant model
 * (plant_fmu/src/model.c), stepped every period with the pump's voltage: the mean of the
 * PWM pin (D11) over the step, gated by the driver enable (D10), scaled 5 V -> 1 V as the
 * driver stage does. The overflow switch (D22) opens at any level at or above the overflow
 * level. Simulated time is held to the wall clock. Lines "set NAME VALUE" on stdin change a
 * plant parameter (FMU variable names: hmax, C2, kq, ...). SIGTERM or SIGINT ends the run.
 */
#define _GNU_SOURCE /* ppoll */
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <sched.h>
#include <signal.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_ioport.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_cycle_timers.h"
#include "sim_elf.h"

#include "../core/config.h"
#include "harness.h"
#include "model.h"

#define F_CPU 16000000UL
#define SERVICE_US 250 /* how often the serial line and the clock are served (simulated µs) */
#define PACE_AHEAD_S 2e-3 /* how far simulated time may run ahead of the wall clock */
#define PACE_BUSY_S 20e-3 /* ... while a request is being answered */
#define ANSWER_S 5e-3     /* a request's answer is awaited this long (simulated s) */

static avr_t *avr;
static sim_state S;
static int link_fd = -1;
static volatile sig_atomic_t stopping;
static bool uart_xon = true;
static uint8_t in_buf[4096], out_buf[4096];
static int in_len, out_len;
static avr_irq_t *uart_in, *overflow_pin;
static bool overflow_open;
static double answer_by;
static bool hold_levels; /* --hold-levels: the plant stands still until the pump first runs */ /* simulated time until which a request is being answered */
static avr_cycle_count_t pwm_edge, pwm_high, step_start;
static bool pwm_level;
static uint64_t noise_state = 0x9E3779B97F4A7C15ULL;

static void fail(const char *msg, const char *what) {
    fprintf(stderr, "mtboard-sim: %s%s\n", msg, what ? what : "");
    exit(2);
}

/* ---------------------------------------------------------------- the rig's signals */

static double noise_mv(void) { /* uniform in +-2.5 mV: the transducer's noise, seeded */
    noise_state ^= noise_state << 13;
    noise_state ^= noise_state >> 7;
    noise_state ^= noise_state << 17;
    return ((double)(noise_state >> 11) / 9007199254740992.0 - 0.5) * 5.0;
}

static void adc_trigger(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    union {
        avr_adc_mux_t mux;
        uint32_t v;
    } e = {.v = value};
    const avr_adc_mux_t mux = e.mux;
    if (mux.kind != ADC_MUX_SINGLE || mux.src > 2) return;
    const double v = MTB_SENSOR_V_ZERO + MTB_SENSOR_V_PER_M * S.model.h[mux.src];
    double mv = v * 1000.0 + noise_mv();
    if (mv < 0) mv = 0;
    avr_raise_irq(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + mux.src),
                  (uint32_t)(mv + 0.5));
}

static void pwm_pin(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    if (pwm_level) pwm_high += avr->cycle - pwm_edge;
    pwm_edge = avr->cycle;
    pwm_level = value != 0;
}

static void enable_pin(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    S.sim_t = (double)avr->cycle / F_CPU;
    if ((value != 0) == S.enable) return;
    S.enable = value != 0;
    trace_line(&S, "pump", "\"on\": %s", S.enable ? "true" : "false");
}

static void lamp_pin(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    S.sim_t = (double)avr->cycle / F_CPU;
    const bool on = value != 0;
    if (on && !S.lamp) {
        const double late = (S.sim_t - S.last_set_t) * 1000.0;
        trace_line(&S, "watchdog",
                   "\"message\": \"watchdog tripped: %.0f ms without SET or SET_READ (timeout %u ms): "
                   "pump stopped\", \"after_ms\": %.1f, \"timeout_ms\": %u, \"pump_on\": %s",
                   late, S.watchdog_ms, late, S.watchdog_ms, S.enable ? "true" : "false");
    }
    S.lamp = on;
}

static void set_overflow(void) {
    const double *h = S.model.h;
    const bool open = h[0] >= S.overflow_level || h[1] >= S.overflow_level ||
                      h[2] >= S.overflow_level;
    avr_raise_irq(overflow_pin, open ? 1 : 0); /* every step: the pin is the switch's */
    if (open == overflow_open) return;
    overflow_open = open;
    trace_line(&S, "overflow", "\"open\": %s", open ? "true" : "false");
}

/* One plant step with the pump's mean voltage over it. */
static avr_cycle_count_t plant_step(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)param;
    if (pwm_level) pwm_high += a->cycle - pwm_edge;
    pwm_edge = a->cycle;
    const double span = (double)(a->cycle - step_start);
    S.pump_v = (S.enable && span > 0) ? (double)pwm_high / span * 1.0 : 0.0;
    pwm_high = 0;
    step_start = a->cycle;
    hold_levels = hold_levels && !S.enable;
    if (!hold_levels) model_step(&S.model.p, S.model.h, S.pump_v, S.period, S.substeps);
    set_overflow();
    return when + (avr_cycle_count_t)(S.period * F_CPU + 0.5);
}

/* ---------------------------------------------------------------- the serial line */

static void flush_out(void) {
    int off = 0;
    while (off < out_len) {
        const ssize_t w = write(link_fd, out_buf + off, (size_t)(out_len - off));
        if (w <= 0) break; /* nobody reads the line: the bytes are lost, as on a wire */
        off += (int)w;
    }
    out_len = 0;
}

static void uart_out(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)param;
    if (out_len < (int)sizeof out_buf) out_buf[out_len++] = (uint8_t)value;
    if (trace_board_byte(&S, (uint8_t)value)) { /* a whole reply: on the wire now, then traced */
        S.sim_t = (double)avr->cycle / F_CPU;
        flush_out();
        trace_reply(&S);
        answer_by = 0;
    }
}

static void uart_xon_cb(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)value; (void)param;
    uart_xon = true;
}

static void uart_xoff_cb(avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq; (void)value; (void)param;
    uart_xon = false;
}

static void parameter_command(char *line);

static bool stdin_open = true;

static void read_commands(void) {
    static char cmd[1024];
    static int cmd_len;
    char buf[512];
    const ssize_t n = read(STDIN_FILENO, buf, sizeof buf);
    if (n == 0 || (n < 0 && errno != EAGAIN)) stdin_open = false; /* no more commands */
    for (ssize_t i = 0; i < n; i++) {
        if (buf[i] == '\n') {
            cmd[cmd_len] = 0;
            parameter_command(cmd);
            cmd_len = 0;
        } else if (cmd_len < (int)sizeof cmd - 1) {
            cmd[cmd_len++] = buf[i];
        }
    }
}

static struct timespec seconds(double t) {
    if (t < 0) t = 0;
    return (struct timespec){(time_t)t, (long)((t - (time_t)t) * 1e9)};
}

/* Serve the line, and hold simulated time to the wall clock: once the simulation is more
 * than PACE_AHEAD_S ahead, wait (for the wall clock or the host's next byte, whichever
 * comes first). Waiting only then keeps the harness's wake-ups, not its latency, low. */
static void pace(void) {
    const double ahead = S.sim_t - (wall_now() - S.wall0);
    /* a request is in the chip: let it answer at the chip's own pace, not the wall clock's */
    const bool busy = S.sim_t < answer_by && ahead < PACE_BUSY_S;
    struct pollfd fds[2] = {{link_fd, POLLIN, 0}, {stdin_open ? STDIN_FILENO : -1, POLLIN, 0}};
    const struct timespec ts = seconds(!busy && ahead > PACE_AHEAD_S ? ahead : 0);
    const int r = ppoll(fds, 2, &ts, NULL);
    if (r > 0 && (fds[0].revents & POLLIN) && in_len < (int)sizeof in_buf) {
        const ssize_t n = read(link_fd, in_buf + in_len, sizeof in_buf - (size_t)in_len);
        if (n > 0) {
            trace_host_bytes(&S, in_buf + in_len, (int)n);
            in_len += (int)n;
        }
    }
    if (r > 0 && (fds[1].revents & (POLLIN | POLLHUP))) read_commands();
    if (r > 0 && (fds[0].revents & POLLHUP) && !(fds[0].revents & POLLIN)) {
        const struct timespec rest = seconds(S.sim_t - (wall_now() - S.wall0));
        nanosleep(&rest, NULL); /* no host on the line: just keep time */
    }
}

static avr_cycle_count_t service(avr_t *a, avr_cycle_count_t when, void *param) {
    (void)param;
    S.sim_t = (double)a->cycle / F_CPU;
    flush_out();
    pace();
    int used = 0;
    while (used < in_len && uart_xon) avr_raise_irq(uart_in, in_buf[used++]);
    if (used > 0) answer_by = S.sim_t + ANSWER_S;
    memmove(in_buf, in_buf + used, (size_t)(in_len - used));
    in_len -= used;
    return when + (avr_cycle_count_t)SERVICE_US * (F_CPU / 1000000);
}

/* simavr's own sleep would usleep; the service timer keeps time instead */
static void no_sleep(avr_t *a, avr_cycle_count_t how_long) { (void)a; (void)how_long; }

/* ---------------------------------------------------------------- configuration */

static const struct {
    const char *name;
    unsigned vr;
} PARAMS[] = {
    {"hmax", vr_hmax}, {"a", vr_a}, {"b", vr_b}, {"c", vr_c}, {"w", vr_w}, {"R", vr_R},
    {"alpha1", vr_alpha1}, {"alpha2", vr_alpha2}, {"alpha3", vr_alpha3}, {"C1", vr_C1},
    {"C2", vr_C2}, {"C3", vr_C3}, {"kq", vr_kq}, {"u0", vr_u0}, {"u_min", vr_u_min},
    {"u_max", vr_u_max}, {"beta3_floor_level", vr_beta3_floor_level},
};

/* NAME=VALUE or NAME VALUE: set one plant parameter; false if there is no such name. */
static bool set_parameter(const char *name, double value) {
    for (size_t i = 0; i < sizeof PARAMS / sizeof PARAMS[0]; i++) {
        if (strcmp(PARAMS[i].name, name) == 0) {
            model_set_real(&S.model, PARAMS[i].vr, value);
            return true;
        }
    }
    return false;
}

static void parameter_command(char *line) {
    char name[64];
    double value;
    if (sscanf(line, "set %63s %lf", name, &value) != 2 || !set_parameter(name, value))
        fprintf(stderr, "mtboard-sim: ignored command %s\n", line);
}

/* SCHED_FIFO at `priority` (0: the normal scheduler): the simulated board is hardware of its
 * own, which the host's other work must not hold up. */
static void realtime(int priority) {
    if (priority <= 0) return;
    const struct sched_param sp = {.sched_priority = priority};
    if (sched_setscheduler(0, SCHED_FIFO, &sp) != 0)
        fprintf(stderr, "mtboard-sim: SCHED_FIFO priority %d not granted (%s): normal scheduler\n",
                priority, strerror(errno));
}

static void parse_args(int argc, char **argv, const char **elf, const char **trace) {
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i], *v = i + 1 < argc ? argv[i + 1] : NULL;
        if (v == NULL) fail("a value is missing after ", a);
        i++;
        if (!strcmp(a, "--elf")) *elf = v;
        else if (!strcmp(a, "--trace")) *trace = v;
        else if (!strcmp(a, "--fd")) link_fd = atoi(v);
        else if (!strcmp(a, "--period")) S.period = atof(v);
        else if (!strcmp(a, "--substeps")) S.substeps = atoi(v);
        else if (!strcmp(a, "--overflow-level")) S.overflow_level = atof(v);
        else if (!strcmp(a, "--priority")) realtime(atoi(v));
        else if (!strcmp(a, "--hold-levels")) hold_levels = atoi(v) != 0;
        else if (!strcmp(a, "--seed")) noise_state ^= (uint64_t)strtoull(v, NULL, 10) * 0x2545F4914F6CDD1DULL;
        else if (!strcmp(a, "--levels")) {
            if (sscanf(v, "%lf,%lf,%lf", &S.model.h[0], &S.model.h[1], &S.model.h[2]) != 3)
                fail("--levels needs H1,H2,H3 in metres, got ", v);
        } else if (!strcmp(a, "--param")) {
            char name[64];
            double value;
            if (sscanf(v, "%63[^=]=%lf", name, &value) != 2 || !set_parameter(name, value))
                fail("--param needs NAME=VALUE with a plant parameter's name, got ", v);
        } else {
            fail("unknown argument ", a);
        }
    }
    if (*elf == NULL || link_fd < 0) fail("usage: mtboard-sim --elf ELF --fd N [...]", NULL);
    if (!(S.period > 0) || S.substeps < 1) fail("--period and --substeps must be positive", NULL);
}

/* simavr's messages go to stderr (stdout carries the ready line), its chatter is dropped */
static void quiet_logger(avr_t *a, const int level, const char *format, va_list ap) {
    (void)a;
    if (level <= LOG_WARNING) vfprintf(stderr, format, ap);
}

static void on_signal(int sig) { (void)sig; stopping = 1; }

static avr_irq_t *pin_irq(char port, int pin) {
    return avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(port), IOPORT_IRQ_PIN0 + pin);
}

static void wire(void) {
    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_cb, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                            adc_trigger, NULL);
    avr_irq_register_notify(pin_irq('B', 5), pwm_pin, NULL);
    avr_irq_register_notify(pin_irq('B', 4), enable_pin, NULL);
    avr_irq_register_notify(pin_irq('B', 7), lamp_pin, NULL);
    overflow_pin = pin_irq('A', 0);
    avr_raise_irq(overflow_pin, 0); /* the switch closed: levels below the top */
    avr_cycle_timer_register(avr, (avr_cycle_count_t)(S.period * F_CPU + 0.5), plant_step, NULL);
    avr_cycle_timer_register_usec(avr, SERVICE_US, service, NULL);
    avr->sleep = no_sleep;
}

int main(int argc, char **argv) {
    const char *elf = NULL, *trace = NULL;
    model_set_start_values(&S.model);
    S.period = 0.01;
    S.substeps = 10;
    S.overflow_level = 0.345;
    parse_args(argc, argv, &elf, &trace);
    char msg[256];
    if (model_check_parameters(&S.model, msg, sizeof msg) != 0) fail(msg, NULL);
    if (trace && !(S.trace = fopen(trace, "a"))) fail("cannot open the trace file ", trace);
    fcntl(link_fd, F_SETFL, fcntl(link_fd, F_GETFL) | O_NONBLOCK);
    fcntl(STDIN_FILENO, F_SETFL, fcntl(STDIN_FILENO, F_GETFL) | O_NONBLOCK);
    avr_global_logger_set(quiet_logger);
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) fail("cannot read the ELF ", elf);
    avr = avr_make_mcu_by_name("atmega2560");
    if (avr == NULL) fail("simavr has no atmega2560 core", NULL);
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->vcc = avr->avcc = avr->aref = (uint32_t)(MTB_VREF * 1000);
    avr->log = 0;
    wire();
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);
    S.wall0 = wall_now();
    trace_line(&S, "ready", "\"message\": \"MT-BOARD firmware %s on simavr atmega2560, real time\"", elf);
    printf("ready\n");
    fflush(stdout);
    int state = cpu_Running;
    while (!stopping && state != cpu_Done && state != cpu_Crashed) state = avr_run(avr);
    S.sim_t = (double)avr->cycle / F_CPU;
    trace_line(&S, "stop", "\"state\": %d, \"lag_s\": %.6f", state, wall_now() - S.wall0 - S.sim_t);
    if (state == cpu_Crashed) fail("the firmware crashed the simulated chip", NULL);
    return 0;
}
