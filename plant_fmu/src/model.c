/* Three-tank plant: start values, equations, parameter checks, get/set by value reference.
 *
 * Every expression is written in the same order of operations as daemon/model/__init__.py so that
 * a Co-Simulation step and daemon.model.step() agree to rounding (the build disables
 * floating-point contraction for the same reason).
 */
#include <math.h>
#include <stdio.h>

#include "model.h"

void model_set_start_values(ModelData *d) {
    PlantParams *p = &d->p;
    p->hmax = 0.35;
    p->a = 0.25;
    p->b = 0.345;
    p->c = 0.10;
    p->w = 0.035;
    p->R = 0.364;
    for (int i = 0; i < 3; i++) p->alpha[i] = 0.5;
    p->C[0] = 1.1081e-4;
    p->C[1] = 8.4315e-5;
    p->C[2] = 8.2107e-5;
    p->kq = 9.78e-5;
    p->u0 = 0.3867;
    p->u_min = 0.54;
    p->u_max = 1.0;
    p->beta3_floor_level = 1e-3;
    for (int i = 0; i < 3; i++) {
        d->h_start[i] = 0.0;
        d->h[i] = 0.0;
    }
    d->nSubsteps = 10;
    d->u = 0.54;
    d->overflow = false;
}

#define FAIL(...)                          \
    do {                                   \
        snprintf(msg, size, __VA_ARGS__);  \
        return -1;                         \
    } while (0)

int model_check_parameters(const ModelData *d, char *msg, size_t size) {
    const PlantParams *p = &d->p;
    const struct {
        const char *name;
        double value;
        bool positive; /* else: only finite */
    } scalars[] = {
        {"hmax", p->hmax, true}, {"a", p->a, true}, {"b", p->b, false}, {"c", p->c, true},
        {"w", p->w, true}, {"R", p->R, true}, {"kq", p->kq, true}, {"u0", p->u0, false},
        {"u_min", p->u_min, false}, {"u_max", p->u_max, false},
        {"beta3_floor_level", p->beta3_floor_level, true},
    };
    for (size_t k = 0; k < sizeof(scalars) / sizeof(scalars[0]); k++) {
        if (!isfinite(scalars[k].value))
            FAIL("parameter '%s' must be finite, got %g", scalars[k].name, scalars[k].value);
        if (scalars[k].positive && !(scalars[k].value > 0))
            FAIL("parameter '%s' must be positive, got %g", scalars[k].name, scalars[k].value);
    }
    if (p->b < 0) FAIL("parameter 'b' must be >= 0 (a negative section widening), got %g", p->b);
    for (int i = 0; i < 3; i++) {
        if (!(p->alpha[i] > 0 && p->alpha[i] <= 1))
            FAIL("parameter 'alpha%d' must lie in (0, 1], got %g", i + 1, p->alpha[i]);
        if (!(p->C[i] > 0 && isfinite(p->C[i])))
            FAIL("parameter 'C%d' must be positive, got %g", i + 1, p->C[i]);
    }
    if (p->u0 < 0) FAIL("parameter 'u0' (pump dead zone) must be >= 0, got %g", p->u0);
    if (!(p->u_min < p->u_max))
        FAIL("parameters 'u_min' (%g) and 'u_max' (%g) are reversed or equal: the control range needs u_min < u_max",
             p->u_min, p->u_max);
    if (!(p->u_max > p->u0))
        FAIL("parameter 'u_max' (%g) must exceed the dead zone u0 (%g)", p->u_max, p->u0);
    if (!(p->hmax < 2 * p->R))
        FAIL("parameter 'hmax' (%g) must be below the bottom tank's diameter 2R (%g)", p->hmax, 2 * p->R);
    if (!(p->beta3_floor_level < p->hmax))
        FAIL("parameter 'beta3_floor_level' (%g) must be below 'hmax' (%g)", p->beta3_floor_level, p->hmax);
    for (int i = 0; i < 3; i++) {
        if (!(d->h_start[i] >= 0 && d->h_start[i] <= p->hmax))
            FAIL("parameter 'H%d_start' must lie in [0, hmax] = [0, %g] m, got %g", i + 1, p->hmax, d->h_start[i]);
    }
    if (d->nSubsteps < 1) FAIL("parameter 'nSubsteps' must be >= 1, got %d", d->nSubsteps);
    return 0;
}

bool model_is_fixed(unsigned vr) {
    return vr == vr_H1_start || vr == vr_H2_start || vr == vr_H3_start;
}

double model_inflow(const PlantParams *p, double u) {
    return p->kq * fmax(u - p->u0, 0.0);
}

void model_rhs(const PlantParams *p, const double h[3], double u, double dh[3]) {
    const double q = model_inflow(p, u);
    double o[3];
    for (int i = 0; i < 3; i++) o[i] = p->C[i] * pow(fmax(h[i], 0.0), p->alpha[i]);
    /* sections: constant, trapezoid, circle held at the floor level near empty */
    const double beta1 = p->a * p->w;
    const double beta2 = p->c * p->w + (h[1] / p->hmax) * p->b * p->w;
    const double r = p->R - fmax(h[2], p->beta3_floor_level);
    const double beta3 = p->w * sqrt(p->R * p->R - r * r);
    dh[0] = (q - o[0]) / beta1;
    dh[1] = (o[0] - o[1]) / beta2;
    dh[2] = (o[1] - o[2]) / beta3;
    for (int i = 0; i < 3; i++) {
        if ((h[i] >= p->hmax && dh[i] > 0) || (h[i] <= 0.0 && dh[i] < 0)) dh[i] = 0.0;
    }
}

static double clip(double x, double lo, double hi) {
    return x < lo ? lo : (x > hi ? hi : x);
}

void model_step(const PlantParams *p, double h[3], double u, double dt, int substeps) {
    const double hs = dt / substeps;
    double k1[3], k2[3], k3[3], k4[3], x[3];
    for (int n = 0; n < substeps; n++) {
        model_rhs(p, h, u, k1);
        for (int i = 0; i < 3; i++) x[i] = h[i] + 0.5 * hs * k1[i];
        model_rhs(p, x, u, k2);
        for (int i = 0; i < 3; i++) x[i] = h[i] + 0.5 * hs * k2[i];
        model_rhs(p, x, u, k3);
        for (int i = 0; i < 3; i++) x[i] = h[i] + hs * k3[i];
        model_rhs(p, x, u, k4);
        for (int i = 0; i < 3; i++)
            h[i] = clip(h[i] + (hs / 6.0) * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]), 0.0, p->hmax);
    }
}

bool model_clip(const PlantParams *p, double h[3]) {
    bool changed = false;
    for (int i = 0; i < 3; i++) {
        const double c = clip(h[i], 0.0, p->hmax);
        changed = changed || c != h[i];
        h[i] = c;
    }
    return changed;
}

bool model_overflowing(const PlantParams *p, const double h[3]) {
    return h[0] >= p->hmax || h[1] >= p->hmax || h[2] >= p->hmax;
}

/* Real parameters by value reference (NULL if vr is not one). */
static double *real_parameter(ModelData *d, unsigned vr) {
    PlantParams *p = &d->p;
    switch (vr) {
        case vr_hmax: return &p->hmax;
        case vr_a: return &p->a;
        case vr_b: return &p->b;
        case vr_c: return &p->c;
        case vr_w: return &p->w;
        case vr_R: return &p->R;
        case vr_alpha1: return &p->alpha[0];
        case vr_alpha2: return &p->alpha[1];
        case vr_alpha3: return &p->alpha[2];
        case vr_C1: return &p->C[0];
        case vr_C2: return &p->C[1];
        case vr_C3: return &p->C[2];
        case vr_kq: return &p->kq;
        case vr_u0: return &p->u0;
        case vr_u_min: return &p->u_min;
        case vr_u_max: return &p->u_max;
        case vr_beta3_floor_level: return &p->beta3_floor_level;
        case vr_H1_start: return &d->h_start[0];
        case vr_H2_start: return &d->h_start[1];
        case vr_H3_start: return &d->h_start[2];
        default: return NULL;
    }
}

ModelStatus model_get_real(const ModelData *d, double time, unsigned vr, double *value) {
    double dh[3];
    switch (vr) {
        case vr_time: *value = time; return MODEL_OK;
        case vr_u: *value = d->u; return MODEL_OK;
        case vr_H1: case vr_H2: case vr_H3: *value = d->h[vr - vr_H1]; return MODEL_OK;
        case vr_q: *value = model_inflow(&d->p, d->u); return MODEL_OK;
        case vr_der_H1: case vr_der_H2: case vr_der_H3:
            model_rhs(&d->p, d->h, d->u, dh);
            *value = dh[vr - vr_der_H1];
            return MODEL_OK;
        default: {
            const double *p = real_parameter((ModelData *)d, vr);
            if (p == NULL) return MODEL_UNKNOWN_VR;
            *value = *p;
            return MODEL_OK;
        }
    }
}

ModelStatus model_set_real(ModelData *d, unsigned vr, double value) {
    if (vr == vr_u) {
        d->u = value;
        return MODEL_OK;
    }
    double *p = real_parameter(d, vr);
    if (p != NULL) {
        *p = value;
        /* before the start of the simulation the levels are their start values */
        if (model_is_fixed(vr)) d->h[vr - vr_H1_start] = value;
        return MODEL_OK;
    }
    switch (vr) {
        case vr_time: case vr_H1: case vr_H2: case vr_H3: case vr_q:
        case vr_der_H1: case vr_der_H2: case vr_der_H3:
            return MODEL_NOT_SETTABLE;
        default:
            return MODEL_UNKNOWN_VR;
    }
}

ModelStatus model_get_integer(const ModelData *d, unsigned vr, int *value) {
    if (vr != vr_nSubsteps) return MODEL_UNKNOWN_VR;
    *value = d->nSubsteps;
    return MODEL_OK;
}

ModelStatus model_set_integer(ModelData *d, unsigned vr, int value) {
    if (vr != vr_nSubsteps) return MODEL_UNKNOWN_VR;
    d->nSubsteps = value;
    return MODEL_OK;
}

ModelStatus model_get_boolean(const ModelData *d, unsigned vr, bool *value) {
    if (vr != vr_overflow) return MODEL_UNKNOWN_VR;
    *value = d->overflow;
    return MODEL_OK;
}
