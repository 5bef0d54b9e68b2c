"""The MCAP log format of tankd: topics, JSON schemas, event kinds and the metadata record.

One module holds the format so that the recorder (writer) and replay (reader) cannot
drift apart. Messages are JSON (message encoding ``json``) described by JSON schemas
(schema encoding ``jsonschema``), which Foxglove plots directly.

- ``/tank/step``: one message per control step (:data:`STEP_SCHEMA`).
- ``/tank/event``: start, stop, set point and mode changes, interlocks, overruns, faults,
  dropped records, rotation, a simulated plant's parameter changes (:data:`EVENT_SCHEMA`).
- Metadata record ``tankd``: the full configuration, the controller design hash, the
  software versions, the plant behind the driver (``driver``: for a simulated plant its
  own parameters, which may differ from the controller's ``[plant]``) and
  :data:`SCHEMA_VERSION` (:func:`encode_metadata`).

Message log times are wall-clock nanoseconds at the moment the loop handed the record
over; the plant (or wall) time of the step is the ``t`` field.
"""

from __future__ import annotations

import functools
import json
import platform
from collections.abc import Mapping
from importlib import metadata as importlib_metadata
from typing import Any

import numpy as np
import orjson

from daemon import __version__

__all__ = [
    "SCHEMA_VERSION",
    "STEP_TOPIC",
    "EVENT_TOPIC",
    "METADATA_NAME",
    "STEP_SCHEMA_NAME",
    "EVENT_SCHEMA_NAME",
    "STEP_SCHEMA",
    "EVENT_SCHEMA",
    "STEP_SCHEMA_JSON",
    "EVENT_SCHEMA_JSON",
    "EVENT_KINDS",
    "JSON_METADATA_KEYS",
    "encode_json",
    "encode_metadata",
    "decode_metadata",
    "software_versions",
]

#: version of this log format; replay refuses logs of another version
SCHEMA_VERSION = 1

STEP_TOPIC = "/tank/step"
EVENT_TOPIC = "/tank/event"
METADATA_NAME = "tankd"
STEP_SCHEMA_NAME = "tankd.Step"
EVENT_SCHEMA_NAME = "tankd.Event"

#: the kinds of ``/tank/event`` messages
EVENT_KINDS = (
    "start",
    "stop",
    "setpoint",
    "controller",
    "interlock",
    "overrun",
    "fault",
    "recovered",
    "dropped",
    "rotate",
    "redesign",
    "plant_change",
)

_LEVEL = {
    "type": ["number", "null"],
    "description": "level (m); null when the reading was not a number",
}
_TRIPLE_OR_NULL = {"type": "array", "items": _LEVEL, "minItems": 3, "maxItems": 3}

STEP_SCHEMA: dict[str, Any] = {
    "$schema": "http://json-schema.org/draft-07/schema#",
    "title": STEP_SCHEMA_NAME,
    "description": f"one control step of tankd (log format {SCHEMA_VERSION})",
    "type": "object",
    "properties": {
        "k": {"type": "integer", "minimum": 0, "description": "cycle index, consecutive"},
        "t": {"type": "number", "description": "plant (fast mode) or wall time since start (s)"},
        "h": {**_TRIPLE_OR_NULL, "description": "measured levels H1, H2, H3 (m)"},
        "h_true": {
            "type": ["array", "null"],
            "items": _LEVEL,
            "minItems": 3,
            "maxItems": 3,
            "description": "true levels (m) when the plant knows them (FMU), else null",
        },
        "h_ref": {
            "type": "array",
            "items": {"type": "number"},
            "minItems": 3,
            "maxItems": 3,
            "description": "set point in force (m)",
        },
        "u": {
            "type": ["number", "null"],
            "description": "applied pump voltage (V); null while stopped",
        },
        "u_cmd": {
            "type": ["number", "null"],
            "description": "controller output before the clamp (V)",
        },
        "controller": {"type": "string", "description": "controller name"},
        "compute_us": {
            "type": "number",
            "minimum": 0,
            "description": "time in controller.update (us)",
        },
        "read_us": {
            "type": "number",
            "minimum": 0,
            "description": "time in the driver's read (us); absent in logs of an older loop",
        },
        "write_us": {
            "type": "number",
            "minimum": 0,
            "description": "time in the driver's write or stop (us); absent as read_us",
        },
        "lateness_us": {"type": "number", "description": "wake-up time after the deadline (us)"},
        "interlock": {
            "type": "string",
            "description": (
                "interlock state: 'ok' while controlling, else 'hold', 'fault' or 'overflow'"
            ),
        },
        "status": {"type": "integer", "description": "driver status of the reading"},
        "diag": {
            "type": "object",
            "description": "controller diagnostics (candidate, cost, matrix index, ...)",
        },
        "h_est": {
            **_TRIPLE_OR_NULL,
            "type": ["array", "null"],
            "description": (
                "estimated levels (m); null without an estimator or when the controller did not run"
            ),
        },
        "d_est": {
            **_TRIPLE_OR_NULL,
            "type": ["array", "null"],
            "description": "estimated disturbances: relative errors of kq, C2, C3 (ekf) or output "
            "disturbances in m (lowpass); null as h_est",
        },
        "h_target": {
            **_TRIPLE_OR_NULL,
            "type": ["array", "null"],
            "description": "steady-state target levels of the estimated model (m); null as h_est",
        },
        "u_target": {
            "type": ["number", "null"],
            "description": "input holding the target in the estimated model (V); null as h_est",
        },
    },
    "required": [
        "k",
        "t",
        "h",
        "h_true",
        "h_ref",
        "u",
        "u_cmd",
        "controller",
        "compute_us",
        "lateness_us",
        "interlock",
        "status",
        "diag",
    ],
}

EVENT_SCHEMA: dict[str, Any] = {
    "$schema": "http://json-schema.org/draft-07/schema#",
    "title": EVENT_SCHEMA_NAME,
    "description": (
        f"a tankd event (log format {SCHEMA_VERSION}); further fields depend on the kind"
    ),
    "type": "object",
    "properties": {
        "kind": {"type": "string", "enum": list(EVENT_KINDS)},
        "message": {"type": "string"},
        "t": {"type": ["number", "null"], "description": "time of the event on the step clock (s)"},
    },
    "required": ["kind", "message", "t"],
}

#: metadata keys whose values are stored as JSON text (the others are plain strings)
JSON_METADATA_KEYS = ("config", "versions", "schema_version", "driver")


def _plain(obj: Any) -> Any:
    """``default`` hook of the JSON encoder: what orjson does not know natively becomes plain
    data.
    """
    if isinstance(obj, Mapping):
        return dict(obj)
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    if isinstance(obj, np.ndarray):  # non-contiguous or of a dtype orjson does not take
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(
        f"{type(obj).__name__} is not JSON serialisable: log plain numbers, strings, lists and "
        "dicts"
    )


def encode_json(obj: Any) -> bytes:
    """Compact JSON bytes of a record; NaN and infinities become ``null`` (JSON has neither).

    orjson: the writer thread encodes one record per control step while holding the
    interpreter lock the loop needs, and orjson does it about ten times faster than the
    standard library, with the same shortest round-trip form of every float.
    """
    return orjson.dumps(obj, default=_plain, option=orjson.OPT_SERIALIZE_NUMPY)


#: the two schemas as the log stores them, encoded once: every file (and the live view) takes
#: these bytes rather than encoding its own copy at each rotation
STEP_SCHEMA_JSON = encode_json(STEP_SCHEMA)
EVENT_SCHEMA_JSON = encode_json(EVENT_SCHEMA)


@functools.cache
def software_versions() -> dict[str, str]:
    """Versions of tankd, Python and the numerical packages (``"not installed"`` when absent).

    Looked up once per process and the same dict returned to every caller, not to be
    changed: a lookup walks every folder of ``sys.path`` and grows importlib's caches, and a
    recorder that rotates every minute for months writes them into every file."""
    out = {"tankd": __version__, "python": platform.python_version()}
    for dist in ("numpy", "fmpy", "casadi", "mcap"):
        try:
            out[dist] = importlib_metadata.version(dist)
        except importlib_metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def encode_metadata(md: Mapping[str, Any]) -> dict[str, str]:
    """The MCAP metadata map (strings only) of the ``tankd`` record.

    ``md`` holds at least ``config`` (the full configuration as a mapping), ``design_hash``
    (a string or None) and ``versions``; missing versions are filled in and
    ``schema_version`` is always :data:`SCHEMA_VERSION`. Keys in :data:`JSON_METADATA_KEYS`
    and any non-string value are stored as JSON; ``design_hash`` None is stored as ``""``.
    """
    full: dict[str, Any] = {"config": {}, "design_hash": None, "versions": software_versions()}
    full.update(md)
    full["schema_version"] = SCHEMA_VERSION
    out: dict[str, str] = {}
    for key, value in full.items():
        if key == "design_hash":
            out[key] = "" if value is None else str(value)
        elif key in JSON_METADATA_KEYS or not isinstance(value, str):
            out[key] = encode_json(value).decode()
        else:
            out[key] = value
    return out


def decode_metadata(raw: Mapping[str, str]) -> dict[str, Any]:
    """Inverse of :func:`encode_metadata` for the known keys (others stay strings).

    Raises ``ValueError`` naming the key when a JSON value cannot be parsed.
    """
    out: dict[str, Any] = dict(raw)
    for key in JSON_METADATA_KEYS:
        if key in raw:
            try:
                out[key] = json.loads(raw[key])
            except json.JSONDecodeError as exc:
                raise ValueError(f"metadata key {key!r} is not valid JSON: {exc}") from None
    if "design_hash" in raw:
        out["design_hash"] = raw["design_hash"] or None
    return out
