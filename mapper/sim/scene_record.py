"""The schema of the scene record a simulated dive log carries, checked field by field.

The record (written by :func:`mapper.sim.record.scene_record`) is a JSON object: the scene
(``name``, ``primitives``, ``reflectivity``, ``labels``), the dive settings (``dive``), the
sonar mounts (``rig``) and the display settings (``display``). A log is input like any
other: a record that does not follow the schema is a :class:`SceneError` naming the field
(``rig.pitch_deg``, ``primitives[3].radius`` ...), never an AttributeError deep inside the
evaluation.
"""

from __future__ import annotations

import dataclasses
import math
import re

from mapper.logs import DiveLog, LogError
from mapper.sim.scenes import _KINDS, Scene, SceneError

RECORD_KEYS = ("name", "primitives", "reflectivity", "labels", "dive", "rig", "display")
RIG_KEYS = ("name", "preset", "pitch_deg", "T_body_horizontal", "T_body_vertical")
DISPLAY_KEYS = ("gain_db", "gamma")


def _number(v: object, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SceneError(f"{field}: expected a finite number, got {v!r}")
    return float(v)


def _object(v: object, field: str, keys: tuple[str, ...]) -> dict:
    if not isinstance(v, dict):
        raise SceneError(f"{field}: expected a JSON object, got {type(v).__name__} {v!r:.40}")
    unknown = sorted(set(v) - set(keys))
    if unknown:
        raise SceneError(f"{field}.{unknown[0]}: unknown key; known keys: {list(keys)}")
    return v


def _matrix(v: object, field: str) -> None:
    if not (isinstance(v, list) and len(v) == 4 and all(isinstance(r, list) for r in v)):
        raise SceneError(f"{field}: expected a 4 x 4 list of numbers")
    for i, row in enumerate(v):
        if len(row) != 4:
            raise SceneError(f"{field}[{i}]: expected 4 numbers, got {len(row)}")
        for j, x in enumerate(row):
            _number(x, f"{field}[{i}][{j}]")


def _check_value(v: object, annotation: str, field: str) -> None:
    """A primitive's field value against its dataclass annotation (a string)."""
    tup = re.fullmatch(r"tuple\[(.*)\]", annotation)
    if tup:
        n = len(tup.group(1).split(","))
        if not isinstance(v, list) or len(v) != n:
            raise SceneError(f"{field}: expected a list of {n} numbers, got {v!r:.60}")
        for k, x in enumerate(v):
            _number(x, f"{field}[{k}]")
    elif annotation == "float":
        _number(v, field)
    elif annotation == "str":
        if not isinstance(v, str):
            raise SceneError(f"{field}: expected a string, got {v!r:.40}")
    elif annotation == "bool":
        if not isinstance(v, bool):
            raise SceneError(f"{field}: expected true or false, got {v!r:.40}")


def _check_primitive(p: object, field: str) -> None:
    if not isinstance(p, dict):
        raise SceneError(f"{field}: expected a JSON object, got {type(p).__name__}")
    kind = p.get("kind")
    if kind not in _KINDS:
        raise SceneError(f"{field}.kind: unknown primitive kind {kind!r}; known: {sorted(_KINDS)}")
    spec = {f.name: f for f in dataclasses.fields(_KINDS[kind])}
    for key, v in p.items():
        if key == "kind":
            continue
        if key not in spec:
            raise SceneError(f"{field}.{key}: not a field of a {kind}; fields: {sorted(spec)}")
        _check_value(v, str(spec[key].type), f"{field}.{key}")
    missing = [
        k
        for k, f in spec.items()
        if k not in p
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise SceneError(f"{field}.{missing[0]}: missing")


def check_scene_record(record: object) -> dict:
    """Validate the whole record; returns it. Raises :class:`SceneError` naming the field."""
    d = _object(record, "scene", RECORD_KEYS)
    if not isinstance(d.get("name"), str):
        raise SceneError(f"name: expected the scene's name as a string, got {d.get('name')!r:.40}")
    prims = d.get("primitives")
    if not isinstance(prims, list) or not prims:
        raise SceneError("primitives: expected a non-empty list of primitives")
    for i, p in enumerate(prims):
        _check_primitive(p, f"primitives[{i}]")
    for key, kind in (("reflectivity", "number"), ("labels", "string")):
        values = d.get(key, [])
        if not isinstance(values, list) or len(values) not in (0, len(prims)):
            raise SceneError(f"{key}: expected a list of {len(prims)} {kind}s")
        for i, v in enumerate(values):
            if kind == "number":
                _number(v, f"{key}[{i}]")
            elif not isinstance(v, str):
                raise SceneError(f"{key}[{i}]: expected a string, got {v!r:.40}")
    if "dive" in d and not isinstance(d["dive"], dict):
        raise SceneError(f"dive: expected a JSON object, got {type(d['dive']).__name__}")
    if "rig" in d:
        rig = _object(d["rig"], "rig", RIG_KEYS)
        for key in ("name", "preset"):
            if key in rig and rig[key] is not None and not isinstance(rig[key], str):
                raise SceneError(f"rig.{key}: expected a string, got {rig[key]!r:.40}")
        if "pitch_deg" in rig:
            pitch = _number(rig["pitch_deg"], "rig.pitch_deg")
            if not -90.0 <= pitch <= 90.0:
                raise SceneError(f"rig.pitch_deg: {pitch} deg is outside [-90, 90]")
        for key in ("T_body_horizontal", "T_body_vertical"):
            if key in rig:
                _matrix(rig[key], f"rig.{key}")
    if "display" in d:
        display = _object(d["display"], "display", DISPLAY_KEYS)
        for key, v in display.items():
            _number(v, f"display.{key}")
    return d


def scene_of_record(record: dict) -> Scene:
    """The :class:`Scene` of a validated record."""
    return Scene.from_dict(check_scene_record(record))


def scene_record(log: DiveLog) -> dict | None:
    """The log's scene record, validated; None if it has none. A bad record is a
    :class:`LogError` naming the file, topic and field."""
    record = log.scene()
    if record is None:
        return None
    try:
        return check_scene_record(record)
    except SceneError as e:
        raise LogError(
            f"{log.path}: topic {log.topics.scene}: scene record field {e}; it is not the "
            "simulator's record: remove the topic from the log (`rosbag filter`) to use the "
            "log without it"
        ) from None
