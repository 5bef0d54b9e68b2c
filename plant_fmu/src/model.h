/* Plant equations and variable access, independent of the FMI version.
 *
 * model.c implements what daemon/model/__init__.py does: rhs() with overflow / empty-tank
 * saturation of the rates, step() as fixed-step RK4 with clipping to [0, hmax] after
 * every sub-step. The FMI glue (fmi2Functions.c) only adds the calling protocol.
 */
#ifndef TANKD_MODEL_H
#define TANKD_MODEL_H

#include <stddef.h>

#include "config.h"

typedef enum {
    MODEL_OK = 0,
    MODEL_UNKNOWN_VR, /* no variable of that type has this value reference */
    MODEL_NOT_SETTABLE /* the variable is computed by the model */
} ModelStatus;

/* Defaults of PlantParams, H*_start = 0, nSubsteps = 10, u = u_min. */
void model_set_start_values(ModelData *d);

/* Check the parameters as PlantParams does. Returns 0 when valid, otherwise writes a
 * message naming the parameter and what is allowed into msg and returns -1. */
int model_check_parameters(const ModelData *d, char *msg, size_t size);

/* True for parameters that may only change before the end of initialisation. */
bool model_is_fixed(unsigned vr);

/* Pump inflow q = kq * max(u - u0, 0) (m^3/s). */
double model_inflow(const PlantParams *p, double u);

/* Level rates dH/dt (m/s); a full tank cannot rise, an empty one cannot fall. */
void model_rhs(const PlantParams *p, const double h[3], double u, double dh[3]);

/* Advance h by dt with u held: RK4 with `substeps` sub-steps, clipped to [0, hmax]. */
void model_step(const PlantParams *p, double h[3], double u, double dt, int substeps);

/* Clip h to [0, hmax]; returns true when some level changed. */
bool model_clip(const PlantParams *p, double h[3]);

/* True while some tank is at (or above) hmax. */
bool model_overflowing(const PlantParams *p, const double h[3]);

ModelStatus model_get_real(const ModelData *d, double time, unsigned vr, double *value);
ModelStatus model_set_real(ModelData *d, unsigned vr, double value);
ModelStatus model_get_integer(const ModelData *d, unsigned vr, int *value);
ModelStatus model_set_integer(ModelData *d, unsigned vr, int value);
ModelStatus model_get_boolean(const ModelData *d, unsigned vr, bool *value);

#endif
