"""Map files whose checksum is right but whose content is not are refused, field named.

Each test writes a real map file, rewrites one field of its payload, recomputes the header
checksum the way the writer does, and loads it: the load must raise :class:`MapError`
naming the field, never load a map that is silently wrong, never raise anything else.
"""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mapper.transforms import make_transform, rpy_to_matrix
from mapper.voxel import MapConfig, MapError, OccupancyMap, SonarFan
from mapper.voxel.persistence import _HEADER, FORMAT_VERSION, MAGIC


def small_map() -> OccupancyMap:
    """Two frames with points and two fans each: every array of the payload is non-empty."""
    rng = np.random.default_rng(0)
    m = OccupancyMap(MapConfig(resolution=0.2))
    bearings = np.linspace(-0.5, 0.5, 16)
    for i in range(2):
        T = make_transform(np.array([0.3 * i, 0.0, -1.0]), rpy_to_matrix(0, 0.2, 0.1 * i))
        pts = np.c_[rng.uniform(2, 4, 200), rng.uniform(-1, 1, 200), rng.uniform(-1, 0, 200)]
        fr = rng.uniform(2.0, 5.0, bearings.size)
        det = np.array([[0.0, 2.0, 2.1], [3.0, 3.0, 3.2]])
        fans = [
            SonarFan(np.eye(4), bearings, fr, 0.35, 0.1, 6.0, 0.02, 0.05, det),
            SonarFan(
                make_transform(np.zeros(3), rpy_to_matrix(np.pi / 2, 0, 0)),
                bearings,
                fr[::-1].copy(),
                0.35,
                0.1,
                6.0,
            ),
        ]
        m.integrate_frame(10 + i, T, pts, fans)
    return m


@pytest.fixture(scope="module")
def valid_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("map") / "valid.vmap"
    small_map().save(path)
    return path


def read_payload(data: bytes) -> tuple[dict[str, np.ndarray], dict]:
    z = np.load(io.BytesIO(data[_HEADER.size :]), allow_pickle=False)
    arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(arrays["meta"].tobytes().decode())


def rewrite(path, arrays: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Write ``arrays`` (and ``meta``) as a map file with a correct header and checksum."""
    arrays = dict(arrays)
    if meta is not None:
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    payload = buf.getvalue()
    digest = hashlib.sha256(payload).digest()
    path.write_bytes(_HEADER.pack(MAGIC, FORMAT_VERSION, len(payload), digest) + payload)


def test_rewritten_valid_payload_still_loads(tmp_path, valid_file):
    # The test's own rewrite must not be what the loader objects to.
    arrays, meta = read_payload(valid_file.read_bytes())
    path = tmp_path / "same.vmap"
    rewrite(path, arrays, meta)
    m = OccupancyMap.load(path)
    assert sorted(m.frame_ids()) == [10, 11]
    assert m.stats()["occupied"] > 0


def _dup_row(a, name):
    a[name] = np.concatenate([a[name], a[name][:1]])
    return a


ARRAY_CORRUPTIONS = {
    # name: (field named in the message, how to corrupt the arrays)
    "negative count": ("counts", lambda a: a["counts"].__setitem__((0, 0, 0), -5) or a),
    "float block keys": ("bkeys", lambda a: {**a, "bkeys": a["bkeys"] + 0.5}),
    "duplicated block key": (
        "bkeys",
        lambda a: {
            **a,
            "bkeys": np.concatenate([a["bkeys"], a["bkeys"][:1]]),
            "counts": np.concatenate([a["counts"], a["counts"][:1]]),
            "stamps": np.concatenate([a["stamps"], a["stamps"][:1]]),
        },
    ),
    "block key out of range": ("bkeys", lambda a: a["bkeys"].__setitem__((0, 0), 2**30) or a),
    "stamps length": ("stamps", lambda a: {**a, "stamps": a["stamps"][:-1]}),
    "NaN pose": ("frame_poses", lambda a: a["frame_poses"].__setitem__((1, 0, 3), np.nan) or a),
    "non-rigid pose": ("frame_poses", lambda a: a["frame_poses"].__setitem__((0, 0, 0), 3.0) or a),
    "NaN point": ("frame_points", lambda a: a["frame_points"].__setitem__((7, 2), np.nan) or a),
    "duplicated frame id": (
        "frame_ids",
        lambda a: a["frame_ids"].__setitem__(1, a["frame_ids"][0]) or a,
    ),
    "negative frame id": ("frame_ids", lambda a: a["frame_ids"].__setitem__(0, -1) or a),
    "point counts do not add up": (
        "frame_npts",
        lambda a: a["frame_npts"].__setitem__(0, a["frame_npts"][0] + 3) or a,
    ),
    "negative point count": (
        "frame_npts",
        lambda a: {**a, "frame_npts": np.array([-1, a["frame_npts"].sum() + 1])},
    ),
    "fan names a missing frame": ("fan_frame", lambda a: a["fan_frame"].__setitem__(0, 7) or a),
    "fan beam counts": ("fan_nbeams", lambda a: a["fan_nbeams"].__setitem__(0, 3) or a),
    "NaN fan scalar": ("fan_scalars", lambda a: a["fan_scalars"].__setitem__((0, 4), np.nan) or a),
    "negative fan range": ("fan_scalars", lambda a: a["fan_scalars"].__setitem__((1, 1), -2) or a),
    "fan detection counts": (
        "fan_ndetections",
        lambda a: a["fan_ndetections"].__setitem__(0, 5) or a,
    ),
    "NaN fan transform": ("fan_T", lambda a: a["fan_T"].__setitem__((0, 1, 1), np.nan) or a),
    "missing array": (
        "fan_bearings",
        lambda a: {k: v for k, v in a.items() if k != "fan_bearings"},
    ),
    "wrong shape": ("frame_points", lambda a: {**a, "frame_points": a["frame_points"].ravel()}),
}


@pytest.mark.parametrize("case", sorted(ARRAY_CORRUPTIONS))
def test_array_field_corruption_is_refused_by_name(tmp_path, valid_file, case):
    field, corrupt = ARRAY_CORRUPTIONS[case]
    arrays, _ = read_payload(valid_file.read_bytes())
    arrays = corrupt({k: v.copy() for k, v in arrays.items()})
    path = tmp_path / "bad.vmap"
    rewrite(path, arrays)
    with pytest.raises(MapError) as e:
        OccupancyMap.load(path)
    msg = str(e.value)
    assert str(path) in msg and field in msg, msg
    assert "\n" not in msg


META_CORRUPTIONS = {
    "negative version": ("version", lambda m: {**m, "version": -3}),
    # loaded before, then every answer failed: protobuf's uint64 map_version cannot hold it
    "version beyond 2^64": ("version", lambda m: {**m, "version": 2**70}),
    "dropped beyond 2^64": ("dropped", lambda m: {**m, "dropped": 2**70}),
    # a boolean is an int to Python: true was a map of 1 m voxels
    "boolean resolution": (
        "resolution",
        lambda m: {**m, "config": {**m["config"], "resolution": True}},
    ),
    "boolean box limit": (
        "max_box_voxels",
        lambda m: {**m, "config": {**m["config"], "max_box_voxels": True}},
    ),
    "text version": ("version", lambda m: {**m, "version": "12"}),
    "reset after version": ("reset_version", lambda m: {**m, "reset_version": m["version"] + 1}),
    "negative dropped": ("dropped", lambda m: {**m, "dropped": -1}),
    "NaN stamp": ("last_update_stamp", lambda m: {**m, "last_update_stamp": float("nan")}),
    "missing key": ("dropped", lambda m: {k: v for k, v in m.items() if k != "dropped"}),
    "unknown key": ("colour", lambda m: {**m, "colour": 1}),
    "negative resolution": (
        "resolution",
        lambda m: {**m, "config": {**m["config"], "resolution": -0.1}},
    ),
    "not an object": ("meta", lambda m: [1, 2]),
}


@pytest.mark.parametrize("case", sorted(META_CORRUPTIONS))
def test_meta_field_corruption_is_refused_by_name(tmp_path, valid_file, case):
    field, corrupt = META_CORRUPTIONS[case]
    arrays, meta = read_payload(valid_file.read_bytes())
    path = tmp_path / "bad.vmap"
    rewrite(path, arrays, corrupt(meta))
    with pytest.raises(MapError) as e:
        OccupancyMap.load(path)
    assert str(path) in str(e.value) and field in str(e.value), str(e.value)


def test_block_stamp_after_map_version_is_refused(tmp_path, valid_file):
    arrays, meta = read_payload(valid_file.read_bytes())
    arrays["stamps"][0] = meta["version"] + 100
    path = tmp_path / "bad.vmap"
    rewrite(path, arrays)
    with pytest.raises(MapError, match="stamps"):
        OccupancyMap.load(path)


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.data())
def test_random_single_field_corruption_never_loads_silently_wrong(tmp_path, valid_file, data):
    """One element of one array set to an arbitrary value: either the map loads and holds
    exactly that value where it belongs (the value was valid there), or MapError."""
    arrays, _ = read_payload(valid_file.read_bytes())
    name = data.draw(st.sampled_from(sorted(k for k in arrays if k != "meta" and arrays[k].size)))
    a = arrays[name].copy()
    flat = a.reshape(-1)
    i = data.draw(st.integers(0, flat.size - 1))
    if np.issubdtype(a.dtype, np.integer):
        value = data.draw(st.integers(np.iinfo(a.dtype).min, np.iinfo(a.dtype).max))
    else:
        value = data.draw(st.floats(allow_nan=True, allow_infinity=True, width=64))
    flat[i] = value
    arrays[name] = a
    path = tmp_path / "prop.vmap"
    rewrite(path, arrays)
    try:
        m = OccupancyMap.load(path)
    except MapError:
        return
    # Loaded: the map holds exactly the file's content (saving it again gives the same
    # arrays, blocks in any order), its frames are finite, and queries answer.
    m.stats()
    m.occupancy(np.zeros((1, 3)))
    again = tmp_path / "again.vmap"
    m.save(again)
    back, _ = read_payload(again.read_bytes())
    order_in, order_back = np.lexsort(arrays["bkeys"].T), np.lexsort(back["bkeys"].T)
    for k in ("bkeys", "counts", "stamps"):
        np.testing.assert_array_equal(back[k][order_back], arrays[k][order_in], err_msg=k)
    for k in arrays:
        if k not in ("meta", "bkeys", "counts", "stamps"):
            np.testing.assert_array_equal(back[k], arrays[k].astype(back[k].dtype), err_msg=k)
    for k in ("frame_poses", "frame_points", "fan_T", "fan_scalars", "fan_bearings"):
        assert np.isfinite(back[k]).all(), k
    assert (back["counts"] >= 0).all()
