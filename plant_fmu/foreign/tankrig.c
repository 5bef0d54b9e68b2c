/* TankRig: the three tanks of docs/plant.md as a lab would export them, not as tankd does.
 *
 * A second, independent FMI 2.0 FMU (Co-Simulation and Model Exchange in one binary) to
 * test and benchmark the FMU driver's mapping on something tankd did not build. It
 * shares no code with plant_fmu/src: its own names and units (levels in cm, the input
 * as a 0-100 % pump duty that stands for 0-1 V), a tunable pump `gain`, `dead_zone` and
 * `valve1..3` (the outflow coefficients, SI), the geometry as constants, and its own
 * integrator: classical RK4 in centimetres with at most 2.5 ms per internal step.
 * A tank at the rim (35 cm) spills: its level saturates and `spilling` is true.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "fmi2Functions.h"

/* the stubs of what this FMU does not support take (and ignore) the standard arguments */
#pragma GCC diagnostic ignored "-Wunused-parameter"

#define INSTANTIATION_TOKEN "{2b8f5d1c-7e3a-4f60-a9d2-6c1b0e4f8a37}"

enum {
    VR_DUTY = 0,
    VR_LEVEL = 1,      /* 1..3: level_top, level_mid, level_bottom (cm) */
    VR_SPILLING = 4,   /* Boolean */
    VR_GAIN = 5,
    VR_DEAD_ZONE = 6,
    VR_VALVE = 7,      /* 7..9 */
    VR_START = 10,     /* 10..12: level_*_start (cm), fixed */
    VR_DER = 13,       /* 13..15: der(level_*) (cm/s) */
    VR_MAX_STEP = 16,  /* tunable: longest internal RK4 step (s) */
    N_VR = 17
};

/* the rig's geometry (m): top tank width, middle tank widening and bottom width, depth,
 * bottom tank radius, rim height, and the level below which the bottom section is held */
static const double A_TOP = 0.25, B_MID = 0.345, C_MID = 0.10, DEPTH = 0.035, R_BOT = 0.364;
static const double RIM_CM = 35.0, FLOOR_M = 1e-3;

typedef enum { INSTANTIATED = 1, INIT = 2, EVENT = 4, CONT = 8, STEP = 16, TERMINATED = 32, FAILED = 64 } State;

typedef struct {
    fmi2CallbackFunctions cb;
    char name[64];
    fmi2Type type;
    State state;
    double time;
    double duty, gain, dead_zone, valve[3], start[3], max_step;
    double level[3]; /* cm */
    int spilling;
} Rig;

static fmi2Status error(Rig *r, const char *fmt, ...) {
    char buf[256];
    va_list ap;
    va_start(ap, fmt);
    vsnprintf(buf, sizeof buf, fmt, ap);
    va_end(ap);
    for (char *c = buf; *c; c++)
        if (*c == '%') *c = ' ';
    if (r != NULL && r->cb.logger != NULL) r->cb.logger(r->cb.componentEnvironment, r->name, fmi2Error, "error", buf);
    if (r != NULL) r->state = FAILED;
    return fmi2Error;
}

static int allowed(Rig *r, int states, const char *fn) {
    if (r == NULL) return 0;
    if (r->state & states) return 1;
    error(r, "%s is not allowed in state %d", fn, (int)r->state);
    return 0;
}

/* level rates (cm/s) at levels h (cm): SI inside, as the physics is written */
static void rates(const Rig *r, const double h[3], double dh[3]) {
    double hm[3], out[3];
    for (int i = 0; i < 3; i++) {
        hm[i] = h[i] / 100.0;
        out[i] = r->valve[i] * sqrt(hm[i] > 0.0 ? hm[i] : 0.0);
    }
    const double volts = r->duty / 100.0;
    const double pump = r->gain * (volts > r->dead_zone ? volts - r->dead_zone : 0.0);
    const double hmax = RIM_CM / 100.0;
    const double s1 = A_TOP * DEPTH;
    const double s2 = C_MID * DEPTH + (hm[1] / hmax) * B_MID * DEPTH;
    const double x3 = R_BOT - (hm[2] > FLOOR_M ? hm[2] : FLOOR_M);
    const double s3 = DEPTH * sqrt(R_BOT * R_BOT - x3 * x3);
    dh[0] = 100.0 * (pump - out[0]) / s1;
    dh[1] = 100.0 * (out[0] - out[1]) / s2;
    dh[2] = 100.0 * (out[1] - out[2]) / s3;
    for (int i = 0; i < 3; i++)
        if ((h[i] >= RIM_CM && dh[i] > 0.0) || (h[i] <= 0.0 && dh[i] < 0.0)) dh[i] = 0.0;
}

static int saturate(Rig *r) {
    int changed = 0;
    for (int i = 0; i < 3; i++) {
        double v = r->level[i] < 0.0 ? 0.0 : (r->level[i] > RIM_CM ? RIM_CM : r->level[i]);
        changed |= v != r->level[i];
        r->level[i] = v;
    }
    r->spilling = r->level[0] >= RIM_CM || r->level[1] >= RIM_CM || r->level[2] >= RIM_CM;
    return changed;
}

static void rk4(Rig *r, double dt) {
    const int n = (int)ceil(dt / r->max_step - 1e-9);
    const double hs = dt / (n > 0 ? n : 1);
    double k1[3], k2[3], k3[3], k4[3], x[3];
    for (int s = 0; s < (n > 0 ? n : 1); s++) {
        rates(r, r->level, k1);
        for (int i = 0; i < 3; i++) x[i] = r->level[i] + 0.5 * hs * k1[i];
        rates(r, x, k2);
        for (int i = 0; i < 3; i++) x[i] = r->level[i] + 0.5 * hs * k2[i];
        rates(r, x, k3);
        for (int i = 0; i < 3; i++) x[i] = r->level[i] + hs * k3[i];
        rates(r, x, k4);
        for (int i = 0; i < 3; i++) r->level[i] += hs / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        saturate(r);
    }
}

static double *parameter(Rig *r, fmi2ValueReference vr) {
    switch (vr) {
        case VR_GAIN: return &r->gain;
        case VR_DEAD_ZONE: return &r->dead_zone;
        case VR_VALVE: case VR_VALVE + 1: case VR_VALVE + 2: return &r->valve[vr - VR_VALVE];
        case VR_START: case VR_START + 1: case VR_START + 2: return &r->start[vr - VR_START];
        case VR_MAX_STEP: return &r->max_step;
        default: return NULL;
    }
}

static fmi2Status check(Rig *r) {
    if (!(r->gain > 0)) return error(r, "gain must be > 0, got %g", r->gain);
    if (!(r->dead_zone >= 0 && r->dead_zone < 1)) return error(r, "dead_zone must lie in [0, 1) V, got %g", r->dead_zone);
    if (!(r->max_step > 0)) return error(r, "max_step must be > 0, got %g", r->max_step);
    for (int i = 0; i < 3; i++) {
        if (!(r->valve[i] > 0)) return error(r, "valve%d must be > 0, got %g", i + 1, r->valve[i]);
        if (!(r->start[i] >= 0 && r->start[i] <= RIM_CM)) return error(r, "start level %d must lie in [0, 35] cm", i + 1);
    }
    return fmi2OK;
}

static void defaults(Rig *r) {
    r->duty = 0.0;
    r->gain = 9.78e-5;
    r->dead_zone = 0.3867;
    r->valve[0] = 1.1081e-4;
    r->valve[1] = 8.4315e-5;
    r->valve[2] = 8.2107e-5;
    r->max_step = 0.0025;
    for (int i = 0; i < 3; i++) r->start[i] = r->level[i] = 0.0;
    r->spilling = 0;
    r->time = 0.0;
}

/* ---------------------------------------------------------------- common */

const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean on, size_t n, const fmi2String cat[]) {
    (void)on, (void)n, (void)cat;
    return c != NULL ? fmi2OK : fmi2Error;
}

fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                              const fmi2CallbackFunctions *cb, fmi2Boolean visible, fmi2Boolean logging) {
    (void)resources, (void)visible, (void)logging;
    if (cb == NULL || cb->allocateMemory == NULL || guid == NULL || strcmp(guid, INSTANTIATION_TOKEN) != 0) return NULL;
    Rig *r = cb->allocateMemory(1, sizeof(Rig));
    if (r == NULL) return NULL;
    r->cb = *cb;
    snprintf(r->name, sizeof r->name, "%s", name ? name : "");
    r->type = type;
    r->state = INSTANTIATED;
    defaults(r);
    return r;
}

void fmi2FreeInstance(fmi2Component c) {
    Rig *r = c;
    if (r != NULL) r->cb.freeMemory(r);
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean tolDef, fmi2Real tol, fmi2Real start, fmi2Boolean stopDef,
                               fmi2Real stop) {
    (void)tolDef, (void)tol, (void)stopDef, (void)stop;
    Rig *r = c;
    if (!allowed(r, INSTANTIATED, "fmi2SetupExperiment")) return fmi2Error;
    r->time = start;
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    Rig *r = c;
    if (!allowed(r, INSTANTIATED, "fmi2EnterInitializationMode")) return fmi2Error;
    r->state = INIT;
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    Rig *r = c;
    if (!allowed(r, INIT, "fmi2ExitInitializationMode") || check(r) != fmi2OK) return fmi2Error;
    memcpy(r->level, r->start, sizeof r->level);
    saturate(r);
    r->state = r->type == fmi2ModelExchange ? EVENT : STEP;
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    Rig *r = c;
    if (!allowed(r, EVENT | CONT | STEP, "fmi2Terminate")) return fmi2Error;
    r->state = TERMINATED;
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    Rig *r = c;
    if (r == NULL) return fmi2Error;
    defaults(r);
    r->state = INSTANTIATED;
    return fmi2OK;
}

/* ---------------------------------------------------------------- values */

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]) {
    Rig *r = c;
    if (r == NULL) return fmi2Error;
    double dh[3];
    rates(r, r->level, dh);
    for (size_t i = 0; i < n; i++) {
        const double *p = parameter(r, vr[i]);
        if (vr[i] == VR_DUTY) v[i] = r->duty;
        else if (vr[i] >= VR_LEVEL && vr[i] < VR_LEVEL + 3) v[i] = r->level[vr[i] - VR_LEVEL];
        else if (vr[i] >= VR_DER && vr[i] < VR_DER + 3) v[i] = dh[vr[i] - VR_DER];
        else if (p != NULL) v[i] = *p;
        else return error(r, "fmi2GetReal: no Real variable has value reference %u", vr[i]);
    }
    return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]) {
    Rig *r = c;
    if (!allowed(r, INSTANTIATED | INIT | EVENT | CONT | STEP, "fmi2SetReal")) return fmi2Error;
    for (size_t i = 0; i < n; i++) {
        double *p = parameter(r, vr[i]);
        const int fixed = vr[i] >= VR_START && vr[i] < VR_START + 3;
        if (vr[i] == VR_DUTY) {
            r->duty = v[i];
        } else if (p != NULL && (!fixed || (r->state & (INSTANTIATED | INIT))) && !(r->state & CONT)) {
            *p = v[i];
        } else {
            return error(r, "fmi2SetReal: value reference %u cannot be set now", vr[i]);
        }
    }
    return (r->state & (EVENT | STEP)) ? check(r) : fmi2OK;
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]) {
    Rig *r = c;
    if (r == NULL) return fmi2Error;
    for (size_t i = 0; i < n; i++) {
        if (vr[i] != VR_SPILLING) return error(r, "fmi2GetBoolean: no Boolean variable has value reference %u", vr[i]);
        v[i] = r->spilling ? fmi2True : fmi2False;
    }
    return fmi2OK;
}

#define NO_VALUES(fn, type, qual)                                                        \
    fmi2Status fn(fmi2Component c, const fmi2ValueReference vr[], size_t n, qual type v[]) { \
        (void)vr, (void)v;                                                               \
        return n == 0 ? fmi2OK : error(c, #fn ": the model has no such variables");      \
    }
NO_VALUES(fmi2GetInteger, fmi2Integer, )
NO_VALUES(fmi2GetString, fmi2String, )
NO_VALUES(fmi2SetInteger, fmi2Integer, const)
NO_VALUES(fmi2SetBoolean, fmi2Boolean, const)
NO_VALUES(fmi2SetString, fmi2String, const)

/* ---------------------------------------------------------------- not supported */

#define UNSUPPORTED(fn, ...)                                       \
    fmi2Status fn(fmi2Component c, __VA_ARGS__) {                  \
        return error(c, #fn " is not supported by this FMU");      \
    }
UNSUPPORTED(fmi2GetFMUstate, fmi2FMUstate *s)
UNSUPPORTED(fmi2SetFMUstate, fmi2FMUstate s)
UNSUPPORTED(fmi2FreeFMUstate, fmi2FMUstate *s)
UNSUPPORTED(fmi2SerializedFMUstateSize, fmi2FMUstate s, size_t *n)
UNSUPPORTED(fmi2SerializeFMUstate, fmi2FMUstate s, fmi2Byte b[], size_t n)
UNSUPPORTED(fmi2DeSerializeFMUstate, const fmi2Byte b[], size_t n, fmi2FMUstate *s)
UNSUPPORTED(fmi2GetDirectionalDerivative, const fmi2ValueReference u[], size_t nu, const fmi2ValueReference k[],
            size_t nk, const fmi2Real dk[], fmi2Real du[])
UNSUPPORTED(fmi2SetRealInputDerivatives, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[],
            const fmi2Real v[])
UNSUPPORTED(fmi2GetRealOutputDerivatives, const fmi2ValueReference vr[], size_t n, const fmi2Integer o[], fmi2Real v[])
UNSUPPORTED(fmi2GetStatus, const fmi2StatusKind s, fmi2Status *v)
UNSUPPORTED(fmi2GetRealStatus, const fmi2StatusKind s, fmi2Real *v)
UNSUPPORTED(fmi2GetIntegerStatus, const fmi2StatusKind s, fmi2Integer *v)
UNSUPPORTED(fmi2GetBooleanStatus, const fmi2StatusKind s, fmi2Boolean *v)
UNSUPPORTED(fmi2GetStringStatus, const fmi2StatusKind s, fmi2String *v)

fmi2Status fmi2CancelStep(fmi2Component c) { return error(c, "fmi2CancelStep: doStep is synchronous"); }

/* ---------------------------------------------------------------- Model Exchange */

fmi2Status fmi2EnterEventMode(fmi2Component c) {
    Rig *r = c;
    if (!allowed(r, EVENT | CONT, "fmi2EnterEventMode")) return fmi2Error;
    r->state = EVENT;
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *info) {
    Rig *r = c;
    if (!allowed(r, EVENT, "fmi2NewDiscreteStates")) return fmi2Error;
    memset(info, 0, sizeof *info);
    info->valuesOfContinuousStatesChanged = saturate(r) ? fmi2True : fmi2False;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    Rig *r = c;
    if (!allowed(r, EVENT, "fmi2EnterContinuousTimeMode")) return fmi2Error;
    r->state = CONT;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSet, fmi2Boolean *event, fmi2Boolean *stop) {
    (void)noSet;
    Rig *r = c;
    if (!allowed(r, CONT, "fmi2CompletedIntegratorStep")) return fmi2Error;
    int outside = 0, full = 0;
    for (int i = 0; i < 3; i++) {
        outside |= r->level[i] < 0.0 || r->level[i] > RIM_CM;
        full |= r->level[i] >= RIM_CM;
    }
    *event = (outside || full != r->spilling) ? fmi2True : fmi2False;
    *stop = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real t) {
    Rig *r = c;
    if (!allowed(r, EVENT | CONT, "fmi2SetTime")) return fmi2Error;
    r->time = t;
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t n) {
    Rig *r = c;
    if (!allowed(r, CONT, "fmi2SetContinuousStates") || n != 3) return fmi2Error;
    memcpy(r->level, x, sizeof r->level);
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real dx[], size_t n) {
    Rig *r = c;
    if (r == NULL || n != 3) return fmi2Error;
    rates(r, r->level, dx);
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real z[], size_t n) {
    (void)z;
    return c != NULL && n == 0 ? fmi2OK : fmi2Error;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    Rig *r = c;
    if (r == NULL || n != 3) return fmi2Error;
    memcpy(x, r->level, sizeof r->level);
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x[], size_t n) {
    if (c == NULL || n != 3) return fmi2Error;
    for (size_t i = 0; i < n; i++) x[i] = RIM_CM;
    return fmi2OK;
}

/* ---------------------------------------------------------------- Co-Simulation */

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean noSet) {
    (void)noSet;
    Rig *r = c;
    if (!allowed(r, STEP, "fmi2DoStep")) return fmi2Error;
    if (!(h > 0)) return error(r, "fmi2DoStep: step size %g must be > 0", h);
    rk4(r, h);
    r->time = t + h;
    return fmi2OK;
}
