"""A computed ADP-MPC design (:class:`Design`) and its file.

A design file is a deterministic zip of ``.npy`` arrays plus ``meta.json`` (readable by
``np.load``): the same design gives the same bytes, and a file is read back only when its
layout (:data:`FORMAT_VERSION`) and its content hash (:func:`content_hash`) check out. How a
design is computed and cached is :mod:`daemon.control.design`.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import threading
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from daemon.config import load_section
from daemon.control.adp_settings import AdpSettings
from daemon.model import Equilibrium, PlantParams

FloatArray = NDArray[np.float64]

__all__ = [
    "Design",
    "DesignError",
    "FORMAT_VERSION",
    "content_hash",
    "save_design",
    "load_design",
]

#: version of the design file layout; part of the cache key
FORMAT_VERSION = 1


class DesignError(ValueError):
    """A design file that cannot be used (missing, corrupt, wrong version or content hash)."""


@dataclass(frozen=True, eq=False)
class Design:
    """A computed ADP-MPC design at one set point (immutable; shared by controllers and threads).

    Attributes:
        settings, params, ref: what it was computed from.
        u_levels: ``U_v`` (V), ascending.
        A, B: continuous linearisation at the set point; ``Ad``, ``Bd`` (shape (3,)) its ZOH at Δ.
        Q, QN: stage and terminal state weights; ``R`` the input weight.
        P: the state block shared by the final level (3x3).
        p, r: the final level's affine parts, shape (μ, 3) and (μ,):
            ``P̄_i = [[P, p_i], [p_iᵀ, r_i]]``.
        sequences: the input sequence (indices into ``u_levels``, in time order) of each P̄_i.
        level_sizes: matrices kept after each level (the terminal level first).
        level_candidates: matrices generated at each level before pruning.
        adp3: indices (into p) optimal somewhere on the ADP-3 grid of the state box.
        region_ptr, region_idx: CSR of the per-region subsets (``regions_per_axis³`` regions,
            region ``(i1 * n + i2) * n + i3`` for level bins ``i_k = floor(h_k / hmax * n)``).
        meta: JSON metadata (settings, plant, set point, sizes, μ, design time, key, hash).
    """

    settings: AdpSettings
    params: PlantParams
    ref: Equilibrium
    u_levels: FloatArray
    A: FloatArray
    B: FloatArray
    Ad: FloatArray
    Bd: FloatArray
    Q: FloatArray
    QN: FloatArray
    R: float
    P: FloatArray
    p: FloatArray
    r: FloatArray
    sequences: NDArray[np.int16]
    level_sizes: NDArray[np.int64]
    level_candidates: NDArray[np.int64]
    adp3: NDArray[np.int64]
    region_ptr: NDArray[np.int64]
    region_idx: NDArray[np.int64]
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def mu(self) -> int:
        """μ, the number of matrices of the final (pruned) level."""
        return int(len(self.r))

    @property
    def key(self) -> str:
        """The hash of the design's inputs (the cache key)."""
        return str(self.meta["key"])

    def value(
        self, x: ArrayLike, subset: ArrayLike | None = None
    ) -> tuple[FloatArray, NDArray[np.intp]]:
        """``V̂(x) = min_i x̄ᵀ P̄_i x̄`` and the minimising ``i`` for deviations ``x`` of shape (K, 3).

        ``subset`` restricts ``i`` to those indices (e.g. ``self.adp3``). Vectorised numpy.
        """
        x = np.atleast_2d(np.asarray(x, dtype=float))
        idx = np.arange(self.mu) if subset is None else np.asarray(subset, dtype=np.intp)
        aff = 2.0 * x @ self.p[idx].T + self.r[idx][None, :]
        j = np.argmin(aff, axis=1)
        quad = np.einsum("ki,ij,kj->k", x, self.P, x)
        return quad + aff[np.arange(len(x)), j], idx[j]

    def rounding_slack(self) -> float:
        """Slack for rounding when two sums of the ADP cost's terms are compared.

        It is 1e-12 of a bound on the terms.

        The terms (``xᵀQx``, ``R dv²``, ``xᵀPx``, ``2 pᵀx``, ``r``, levels anywhere in the
        box) round by a few units in the last place of the largest; a thousand times that.
        Used where a bound lets work be skipped without changing the result.
        """
        hmax = self.params.hmax
        span = 3.0 * hmax * hmax
        terms = (
            (np.abs(self.Q).sum() + np.abs(self.P).sum()) * span
            + self.R * (self.params.u_max - self.params.u_min) ** 2
            + 2.0 * float(np.abs(self.p).sum(axis=1).max()) * hmax
            + float(np.abs(self.r).max())
        )
        return 1e-12 * float(terms)

    def value_nonnegative(self) -> bool:
        """Whether every ``P̄_i`` is PSD (to :meth:`rounding_slack`), so that ``V̂ >= 0``."""
        lam = min(
            float(
                np.linalg.eigvalsh(
                    np.block(
                        [[self.P, self.p[i, :, None]], [self.p[i, None, :], self.r[i, None, None]]]
                    )
                )[0]
            )
            for i in range(self.mu)
        )
        return lam >= -self.rounding_slack()

    def arrays(self) -> dict[str, np.ndarray]:
        """The numeric content by name (what the ``.npz`` holds)."""
        return {
            "u_levels": self.u_levels,
            "A": self.A,
            "B": self.B,
            "Ad": self.Ad,
            "Bd": self.Bd,
            "Q": self.Q,
            "QN": self.QN,
            "R": np.array([self.R]),
            "P": self.P,
            "p": self.p,
            "r": self.r,
            "sequences": self.sequences,
            "level_sizes": self.level_sizes,
            "level_candidates": self.level_candidates,
            "adp3": self.adp3,
            "region_ptr": self.region_ptr,
            "region_idx": self.region_idx,
        }


def content_hash(arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 of the arrays by name, with their dtypes and shapes (the ``content_sha256`` of
    a design's metadata)."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


def save_design(design: Design, path: str | Path) -> Path:
    """Write ``design`` to ``path`` (``.npz``), atomically; the same design gives the same bytes."""
    path = Path(path)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in sorted(design.arrays().items()):
            data = io.BytesIO()
            np.lib.format.write_array(data, np.ascontiguousarray(arr), allow_pickle=False)
            zf.writestr(zipfile.ZipInfo(f"{name}.npy", _ZIP_TIME), data.getvalue())
        zf.writestr(
            zipfile.ZipInfo("meta.json", _ZIP_TIME),
            json.dumps(design.meta, sort_keys=True, indent=1),
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return path


def load_design(path: str | Path) -> Design:
    """Read a design file, checking its format version and content hash (:class:`DesignError`)."""
    path = Path(path)
    meta, arrays = _read_design_file(path)
    try:
        settings = load_section(AdpSettings, meta["settings"], "controller.adp")
        params = PlantParams.from_mapping(meta["plant"])
    except (TypeError, ValueError) as exc:
        raise DesignError(f"design file {str(path)!r} has unusable metadata: {exc}") from None
    sp = meta["setpoint"]
    h1, h2, h3 = (float(v) for v in sp["h"])
    ref = Equilibrium(
        h=(h1, h2, h3),
        u=float(sp["u"]),
        q=float(sp["q"]),
        tank=int(sp.get("tank", 0)),
    )
    return Design(
        settings=settings,
        params=params,
        ref=ref,
        meta=meta,
        R=float(arrays.pop("R")[0]),
        **arrays,
    )


def _read_design_file(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The metadata and the arrays of a design file, its format and content hash checked."""
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read("meta.json"))
            arrays = {
                n[:-4]: np.lib.format.read_array(io.BytesIO(zf.read(n)), allow_pickle=False)
                for n in zf.namelist()
                if n.endswith(".npy")
            }
    except FileNotFoundError:
        raise DesignError(
            f"design file {str(path)!r} does not exist; create it with 'tankd design -o {path}'"
        ) from None
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as exc:
        raise DesignError(
            f"design file {str(path)!r} is not a tankd design ({exc}); "
            "recreate it with 'tankd design'"
        ) from None
    if meta.get("format") != FORMAT_VERSION:
        raise DesignError(
            f"design file {str(path)!r} has format {meta.get('format')!r}, "
            f"this tankd reads format {FORMAT_VERSION}; "
            "recreate it with 'tankd design'"
        )
    if content_hash(arrays) != meta.get("content_sha256"):
        raise DesignError(
            f"design file {str(path)!r} is corrupt (content hash mismatch); "
            "recreate it with 'tankd design'"
        )
    return meta, arrays
