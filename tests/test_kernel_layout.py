"""The packed vectors of the compiled kernels: each field packed and read back by its name.

Known, distinct values go in through the packers (:func:`daemon.model._jit.pack`,
:func:`daemon.control._adp_pack.pack_fx`, :func:`~daemon.control._adp_pack.pack`); the
compiled readers (``unpack``, ``_design``, ``_heq``, ``_unpack_args``, ``_point_args``)
must return each of them under its name. A field added to a layout without its reader (or
the other way round) moves an offset and fails here.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from daemon.control import _adp_jit, _adp_pack
from daemon.model import PlantParams
from daemon.model import _jit as _model_jit
from daemon.model._layout import Layout, LayoutError

# distinct values, so that a value read at a wrong offset cannot pass
PARAMS = PlantParams(
    hmax=0.41,
    a=0.23,
    b=0.31,
    c=0.12,
    w=0.037,
    R=0.38,
    alpha=(0.51, 0.52, 0.53),
    C=(1.01e-4, 8.02e-5, 8.03e-5),
    kq=9.1e-5,
    u0=0.33,
    beta3_floor_level=2e-3,
)
FX_VALUES: dict[str, Any] = {
    "heq": np.array([0.11, 0.12, 0.13]),
    "ueq": 0.77,
    "Q": np.arange(1.0, 10.0).reshape(3, 3),
    "R": 0.015,
    "P": np.arange(11.0, 20.0).reshape(3, 3),
    "Ad": np.arange(21.0, 30.0).reshape(3, 3),
    "Bd": np.array([31.0, 32.0, 33.0]),
    "delta": 19.0,
    "hi": 0.345,
    "umin": 0.54,
    "umax": 0.99,
    "slack": 1e-9,
    "pp": _model_jit.pack(PARAMS),
}


def test_plant_parameters_read_back_by_name_in_python_and_compiled_code() -> None:
    pp = _model_jit.pack(PARAMS)
    assert len(pp) == _model_jit.N_PACKED == _model_jit.PP.size
    from_python = _model_jit.params_tuple(pp)
    compiled = _model_jit.unpack(pp)
    assert _model_jit.PP.names == compiled._fields
    for name in compiled._fields:
        want = getattr(PARAMS, name)
        assert getattr(from_python, name) == want, name
        assert getattr(compiled, name) == want, name


def test_every_kernel_parameter_is_a_plant_parameter() -> None:
    fields = {f.name for f in dataclasses.fields(PlantParams)}
    assert set(_model_jit.PP.names) <= fields


def test_design_vector_reads_back_by_name() -> None:
    fx = _adp_pack.pack_fx(**FX_VALUES)
    assert len(fx) == _adp_pack.FX.size
    for name, got in _adp_pack.FX.unpack(fx).items():
        np.testing.assert_array_equal(got, np.reshape(FX_VALUES[name], -1), err_msg=name)
    Q, R, P, ueq, umin, umax, hmax, delta = _adp_jit._design(fx)
    np.testing.assert_array_equal(Q, FX_VALUES["Q"].reshape(-1))
    np.testing.assert_array_equal(P, FX_VALUES["P"].reshape(-1))
    assert (R, ueq, umin, umax, delta) == tuple(
        FX_VALUES[n] for n in ("R", "ueq", "umin", "umax", "delta")
    )
    assert hmax == PARAMS.hmax
    assert _adp_jit._heq(fx) == tuple(FX_VALUES["heq"])
    scalars = {"ueq": _adp_pack.FX_UEQ, "hi": _adp_pack.FX_HI, "slack": _adp_pack.FX_SLACK}
    for name, at in scalars.items():
        assert fx[at] == FX_VALUES[name], name
    np.testing.assert_array_equal(fx[_adp_pack.FX_AD : _adp_pack.FX_AD + 9], np.arange(21.0, 30.0))
    np.testing.assert_array_equal(fx[_adp_pack.FX_BD : _adp_pack.FX_BD + 3], FX_VALUES["Bd"])


def _packed() -> tuple[dict[str, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(3)
    arrays = {
        "cand": np.array([0.9, 0.55, 0.78, 0.6]),
        "offsets": np.array([-0.02, 0.02]),
        "pt": rng.normal(size=(3, 7)),
        "r": rng.normal(size=7),
        "reg_ptr": np.array([0, 3, 7, 14], dtype=np.int64),
        "gidx": np.array([6, 5, 4, 3, 2, 1, 0], dtype=np.int64),
    }
    fx = _adp_pack.pack_fx(**FX_VALUES)
    a = arrays
    packed = _adp_pack.pack(
        fx, a["cand"], a["offsets"], 5, 3, True, False, a["pt"], a["r"], a["reg_ptr"], a["gidx"]
    )
    return arrays, packed


def _check_args(got: _adp_pack.SolveArgs, arrays: dict[str, np.ndarray]) -> None:
    for name, want in arrays.items():
        np.testing.assert_array_equal(getattr(got, name), want, err_msg=name)
    np.testing.assert_array_equal(got.fx, _adp_pack.pack_fx(**FX_VALUES))
    # candidates visited by |v - u_eq| (u_eq = 0.77): 0.78, 0.9, 0.6, 0.55
    np.testing.assert_array_equal(got.order, [2, 0, 3, 1])
    header = {
        _adp_pack.IX_NAXIS: 5,
        _adp_pack.IX_SUBSTEPS: 3,
        _adp_pack.IX_LINEAR: 1,
        _adp_pack.IX_CONSTRAINED: 0,
        _adp_pack.IX_NC: 4,
        _adp_pack.IX_NW: 2,
        _adp_pack.IX_NPTR: 4,
        _adp_pack.IX_REGION_CURRENT: 0,
    }
    for at, value in header.items():
        assert got.ix[at] == value, _adp_pack.IX.names[at]


def test_controller_arrays_read_back_by_name_from_the_three_vectors() -> None:
    arrays, (fv, iv, tab) = _packed()
    _check_args(_adp_jit._unpack_args(fv, iv, tab), arrays)


def test_controller_arrays_read_back_by_name_from_the_one_vector() -> None:
    arrays, packed = _packed()
    _check_args(_adp_jit._point_args(_adp_pack.pack_point(*packed)), arrays)


def test_a_layout_refuses_missing_extra_and_wrongly_sized_fields() -> None:
    lay = Layout(("x", 1), ("v", 3))
    assert (lay["x"], lay["v"], lay.size) == (0, 1, 4)
    with pytest.raises(LayoutError, match="missing"):
        lay.pack({"x": 1.0})
    with pytest.raises(LayoutError, match="not in the layout"):
        lay.pack({"x": 1.0, "v": [1, 2, 3], "y": 2.0})
    with pytest.raises(LayoutError, match="takes 3 values"):
        lay.pack({"x": 1.0, "v": [1, 2]})
    with pytest.raises(LayoutError, match="twice"):
        Layout(("x", 1), ("x", 2))


def test_pack_refuses_a_design_vector_of_another_layout() -> None:
    arrays, _ = _packed()
    short = _adp_pack.pack_fx(**FX_VALUES)[:-1]
    with pytest.raises(LayoutError, match="FX"):
        _adp_pack.pack(
            short,
            arrays["cand"],
            arrays["offsets"],
            1,
            2,
            False,
            False,
            arrays["pt"],
            arrays["r"],
            arrays["reg_ptr"],
            arrays["gidx"],
        )
