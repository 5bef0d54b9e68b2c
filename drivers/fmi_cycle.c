/* One Co-Simulation cycle of an FMI 2.0 FMU in one call: set the input, step, read back.
 *
 * The FMU driver (drivers/fmu.py, through drivers/fmi_cycle.py) fills one tankd_cycle at
 * open with the FMU's own function pointers, its component, the value references and the
 * buffers, and then calls tankd_cs_cycle once per loop period instead of making three or
 * four ctypes calls: fmi2SetReal of the input, fmi2DoStep, fmi2GetReal of the levels (and
 * of a Real flag), fmi2GetBoolean or fmi2GetInteger of a Boolean or Integer flag.
 *
 * The mapping's conversions are done here as the Python side does them, operation for
 * operation (the input (u - offset) / scale, each level raw * scale + offset), so that both
 * paths give the same bits.  The first call that returns discard, error, fatal or pending
 * stops the cycle: its status is returned and `failed` names which call it was.  A cycle
 * whose calls all succeed (warnings included) returns 0 (fmi2OK).
 *
 * Built with TANKD_PYTHON defined (and Python's headers), the library is also the extension
 * module tankd_cycle, whose cycle(address, u, t, h) makes the same call: a Python call of
 * a C function with a fixed argument list, without the argument conversions of a ctypes
 * call.  Built without, it is the plain library that ctypes loads.
 */
#ifdef TANKD_PYTHON
#define PY_SSIZE_T_CLEAN
#include <Python.h> /* before the standard headers, as Python's documentation asks */
#endif
#include <stddef.h>

#include "fmi2FunctionTypes.h"

/* which call of the cycle failed (the driver maps these to the FMI function names) */
enum { TANKD_NONE = 0, TANKD_SET_REAL = 1, TANKD_DO_STEP = 2, TANKD_GET_REAL = 3, TANKD_GET_FLAG = 4 };

/* the overflow flag: none, read by a call of its own, or the Real after the levels */
enum { TANKD_FLAG_NONE = 0, TANKD_FLAG_BOOLEAN = 1, TANKD_FLAG_INTEGER = 2, TANKD_FLAG_REAL = 3 };

typedef struct {
    fmi2SetRealTYPE *set_real;
    fmi2DoStepTYPE *do_step;
    fmi2GetRealTYPE *get_real;
    fmi2GetBooleanTYPE *get_boolean;
    fmi2GetIntegerTYPE *get_integer;
    fmi2Component component;
    fmi2ValueReference in_ref;
    int in_unit;           /* the input needs no conversion */
    double in_scale, in_offset;
    const fmi2ValueReference *out_refs;
    size_t n_out;          /* the three levels, then a Real flag if there is one */
    double *out_raw;       /* n_out values as the FMU gives them */
    int unit;              /* the levels need no conversion */
    const double *scale, *offset;
    double *levels;        /* the three levels in tankd's units */
    int flag_kind;         /* TANKD_FLAG_* */
    fmi2ValueReference flag_ref;
    int *flag;             /* 1 while the flag is true (non-zero), else 0 */
    int failed;            /* TANKD_* of the failed call, TANKD_NONE when all succeeded */
} tankd_cycle;

/* fmi2Warning is a success: only statuses above it fail */
#define FAILED(status) ((status) > fmi2Warning)

__attribute__((visibility("default"))) int tankd_cs_cycle(tankd_cycle *c, double u, double t,
                                                          double h)
{
    fmi2Status status;
    fmi2Real value = c->in_unit ? u : (u - c->in_offset) / c->in_scale;

    c->failed = TANKD_SET_REAL;
    status = c->set_real(c->component, &c->in_ref, 1, &value);
    if (FAILED(status)) return (int)status;
    c->failed = TANKD_DO_STEP;
    status = c->do_step(c->component, t, h, fmi2True);
    if (FAILED(status)) return (int)status;
    c->failed = TANKD_GET_REAL;
    status = c->get_real(c->component, c->out_refs, c->n_out, c->out_raw);
    if (FAILED(status)) return (int)status;
    for (int i = 0; i < 3; i++) {
        c->levels[i] = c->unit ? c->out_raw[i] : c->out_raw[i] * c->scale[i] + c->offset[i];
    }
    c->failed = TANKD_GET_FLAG;
    status = fmi2OK;
    if (c->flag_kind == TANKD_FLAG_BOOLEAN) {
        status = c->get_boolean(c->component, &c->flag_ref, 1, c->flag);
    } else if (c->flag_kind == TANKD_FLAG_INTEGER) {
        status = c->get_integer(c->component, &c->flag_ref, 1, c->flag);
    } else {
        *c->flag = c->flag_kind == TANKD_FLAG_REAL && c->out_raw[3] != 0.0;
    }
    if (FAILED(status)) return (int)status;
    *c->flag = *c->flag != 0;
    c->failed = TANKD_NONE;
    return (int)fmi2OK;
}

#ifdef TANKD_PYTHON
/* cycle(address, u, t, h) -> status: tankd_cs_cycle on the tankd_cycle at `address`, with
 * the interpreter lock held throughout (as a PyDLL call of the plain library) */
static PyObject *tankd_py_cycle(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    (void)self;
    if (nargs != 4) {
        PyErr_Format(PyExc_TypeError, "cycle(address, u, t, h) takes 4 arguments, got %zd",
                     nargs);
        return NULL;
    }
    tankd_cycle *c = PyLong_AsVoidPtr(args[0]);
    double u = PyFloat_AsDouble(args[1]);
    double t = PyFloat_AsDouble(args[2]);
    double h = PyFloat_AsDouble(args[3]);
    if (PyErr_Occurred()) return NULL;
    if (c == NULL) {
        PyErr_SetString(PyExc_ValueError, "cycle(address, ...): the address is 0");
        return NULL;
    }
    return PyLong_FromLong(tankd_cs_cycle(c, u, t, h));
}

static PyMethodDef tankd_methods[] = {
    {"cycle", (PyCFunction)(void (*)(void))tankd_py_cycle, METH_FASTCALL,
     "cycle(address, u, t, h) -> status: one FMU cycle (tankd_cs_cycle)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef tankd_module = {
    PyModuleDef_HEAD_INIT, "tankd_cycle", "One Co-Simulation cycle of an FMU in one C call.", -1,
    tankd_methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit_tankd_cycle(void) { return PyModule_Create(&tankd_module); }
#endif
