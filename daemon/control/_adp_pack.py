"""The packed form of one ADP controller for the compiled step (:mod:`._adp_jit`).

The kernels take a controller as three flat vectors, ``(fv, iv, tab)``, or as one
(:func:`pack_point`): each dispatched argument costs time. Their layouts are declared here
once (:data:`FX`, :data:`IX`, :class:`SolveArgs`); the packers write by field name and
the kernels read offsets taken from these declarations, so that no offset is computed by
hand (``tests/test_kernel_layout.py`` reads each field back by name).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from daemon.model._jit import N_PACKED, PP_HMAX
from daemon.model._layout import Layout, LayoutError

#: layout of the packed float vector ``fx`` of one design (:func:`pack_fx`): the set point
#: ``heq`` and ``ueq``, the weights ``Q`` (3x3, row-major) and ``R``, the terminal ``P``
#: (3x3), the linear model ``Ad`` (3x3) and ``Bd``, the step Δ, the level limit ``hi``,
#: the input range, the skip's ``slack`` and the plant parameters ``pp``
#: (:data:`daemon.model._jit.PP`)
FX = Layout(
    ("heq", 3),
    ("ueq", 1),
    ("Q", 9),
    ("R", 1),
    ("P", 9),
    ("Ad", 9),
    ("Bd", 3),
    ("delta", 1),
    ("hi", 1),
    ("umin", 1),
    ("umax", 1),
    ("slack", 1),
    ("pp", N_PACKED),
)
FX_HEQ, FX_UEQ, FX_Q, FX_R, FX_P = (FX[n] for n in ("heq", "ueq", "Q", "R", "P"))
FX_AD, FX_BD, FX_DELTA, FX_HI = (FX[n] for n in ("Ad", "Bd", "delta", "hi"))
FX_UMIN, FX_UMAX, FX_SLACK, FX_PP = (FX[n] for n in ("umin", "umax", "slack", "pp"))
FX_Q_END, FX_P_END = FX.span("Q").stop, FX.span("P").stop
#: the plant's level limit inside ``fx`` (the first entry of its parameters)
FX_HMAX = FX_PP + PP_HMAX
#: the header of the packed int vector ``ix`` of :func:`pack`: regions per axis, RK4
#: substeps, linear?, constrained?, the number of candidates, of stage-2 offsets and of
#: region pointers, and whether the region is that of the current state (1, the paper's
#: literal ADP-3) or of each prediction (0). After the header: the candidates' visiting
#: order (by |v - u_eq|), the region pointers, the column map
IX = Layout(
    ("naxis", 1),
    ("substeps", 1),
    ("linear", 1),
    ("constrained", 1),
    ("nc", 1),
    ("nw", 1),
    ("nptr", 1),
    ("region_current", 1),
)
IX_NAXIS, IX_SUBSTEPS, IX_LINEAR, IX_CONSTRAINED = (
    IX[n] for n in ("naxis", "substeps", "linear", "constrained")
)
IX_NC, IX_NW, IX_NPTR, IX_REGION_CURRENT = (IX[n] for n in ("nc", "nw", "nptr", "region_current"))
#: header length of ``ix``
IX_HEADER = IX.size
#: the packed float vector ``fv`` of :func:`pack`: ``fx``, then the candidates, then the
#: stage-2 offsets (their counts in ``ix``)
FX_SIZE = FV_CAND = FX.size


class SolveArgs(NamedTuple):
    """The arrays of one controller that :func:`_solve_state` reads, by name.

    Unpacked inside compiled code from the vectors of :func:`pack` (:func:`_unpack_args`).
    """

    cand: NDArray[np.float64]  # candidate inputs (V)
    order: NDArray[np.int64]  # visiting order of the candidates (by |v - u_eq|)
    offsets: NDArray[np.float64]  # stage-2 offsets (V), empty without stage 2
    fx: NDArray[np.float64]  # the design's numbers, layout :data:`FX`
    ix: NDArray[np.int64]  # header :data:`IX`, then order, region pointers, column map
    pt: NDArray[np.float64]  # p_i^T of every matrix, shape (3, total)
    r: NDArray[np.float64]  # r_i of every matrix
    reg_ptr: NDArray[np.int64]  # region g owns columns reg_ptr[g]:reg_ptr[g+1]
    gidx: NDArray[np.int64]  # column -> the design's matrix index


def pack_fx(
    heq: NDArray[np.float64],
    ueq: float,
    Q: NDArray[np.float64],
    R: float,
    P: NDArray[np.float64],
    Ad: NDArray[np.float64],
    Bd: NDArray[np.float64],
    delta: float,
    hi: float,
    umin: float,
    umax: float,
    slack: float,
    pp: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Pack the fixed float data of one design into one vector, layout :data:`FX`.

    One vector instead of thirteen arguments: each dispatched argument costs time.
    ``slack``: how far a candidate's lower bound ``L(x, v)`` must pass the best cost before
    the step skips it (:meth:`~daemon.control.design_file.Design.rounding_slack`; ``inf``: never).
    """
    values = dict(heq=heq, ueq=ueq, Q=Q, R=R, P=P, Ad=Ad, Bd=Bd, delta=delta, hi=hi)
    values.update(umin=umin, umax=umax, slack=slack, pp=pp)
    return FX.pack(values)


def pack_point(
    fv: NDArray[np.float64], iv: NDArray[np.int64], tab: NDArray[np.float64]
) -> NDArray[np.float64]:
    """``(fv, iv, tab)`` of :func:`pack` as one float vector for :func:`solve_point` (the ints by
    their bits).
    """
    head = np.array([len(fv), len(iv), tab.shape[1]], dtype=np.float64)
    iv = np.ascontiguousarray(iv, dtype=np.int64)
    return np.concatenate([head, fv, iv.view(np.float64), np.ascontiguousarray(tab).reshape(-1)])


def pack(
    fx: NDArray[np.float64],
    cand: NDArray[np.float64],
    offsets: NDArray[np.float64],
    n_axis: int,
    substeps: int,
    linear: bool,
    constrained: bool,
    pt: NDArray[np.float64],
    r: NDArray[np.float64],
    reg_ptr: NDArray[np.int64],
    gidx: NDArray[np.int64],
    region_current: bool = False,
) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Pack one controller's data into ``(fv, iv, tab)`` for :func:`solve` (each dispatched argument
    costs time).
    """
    if len(fx) != FX.size:
        raise LayoutError(f"fx has {len(fx)} entries, the layout FX needs {FX.size} (pack_fx)")
    fv = np.concatenate([fx, cand, offsets]).astype(np.float64)
    head = IX.pack(
        {
            "naxis": n_axis,
            "substeps": substeps,
            "linear": int(linear),
            "constrained": int(constrained),
            "nc": len(cand),
            "nw": len(offsets),
            "nptr": len(reg_ptr),
            "region_current": int(region_current),
        },
        dtype=np.int64,
    )
    order = np.argsort(np.abs(np.asarray(cand) - fx[FX_UEQ]), kind="stable")
    iv = np.concatenate([head, order, reg_ptr, gidx]).astype(np.int64)
    tab = np.ascontiguousarray(np.vstack([pt, r[None, :]]), dtype=np.float64)
    return fv, iv, tab
