/* Three-tank plant FMU: model identifier, value references and model data.
 *
 * The equations are those of daemon/model/__init__.py (the Python source of truth); the tests
 * keep both implementations in agreement. Value references are fixed: drivers and logs
 * refer to them, and modelDescription.xml must list the same numbers.
 */
#ifndef TANKD_CONFIG_H
#define TANKD_CONFIG_H

#include <stdbool.h>

#define MODEL_IDENTIFIER ThreeTank
#define INSTANTIATION_TOKEN "{5f0c2f7e-6a7b-4d0e-9b1c-3a2d1e0f7c42}"

#define NX 3 /* continuous states: H1, H2, H3 */
#define NZ 0 /* event indicators: none (overflow is a step event) */

typedef enum {
    vr_time = 0,
    vr_u = 1,
    vr_H1 = 2,
    vr_H2 = 3,
    vr_H3 = 4,
    vr_q = 5,
    vr_der_H1 = 6,
    vr_der_H2 = 7,
    vr_der_H3 = 8,
    vr_overflow = 9,
    vr_hmax = 10,
    vr_a = 11,
    vr_b = 12,
    vr_c = 13,
    vr_w = 14,
    vr_R = 15,
    vr_alpha1 = 16,
    vr_alpha2 = 17,
    vr_alpha3 = 18,
    vr_C1 = 19,
    vr_C2 = 20,
    vr_C3 = 21,
    vr_kq = 22,
    vr_u0 = 23,
    vr_u_min = 24,
    vr_u_max = 25,
    vr_beta3_floor_level = 26,
    vr_H1_start = 27,
    vr_H2_start = 28,
    vr_H3_start = 29,
    vr_nSubsteps = 30
} ValueReference;

/* The fields of daemon.model.PlantParams, same names and defaults. */
typedef struct {
    double hmax, a, b, c, w, R;
    double alpha[3];
    double C[3];
    double kq, u0, u_min, u_max;
    double beta3_floor_level;
} PlantParams;

typedef struct {
    PlantParams p;
    double h_start[3]; /* initial levels (m) */
    int nSubsteps;     /* RK4 sub-steps per Co-Simulation step */
    double u;          /* pump input (V), held over a step */
    double h[3];       /* levels (m): the continuous state */
    bool overflow;     /* discrete: some tank is at hmax */
} ModelData;

#endif
