"""The IMU read as columns (mapper.logs.imu_wire) gives exactly what decoding each message
gives: the same samples, the same drop counts, the same error for a damaged message."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_logs import ping

import mapper.logs.reader as reader_module
from mapper.logs import DiveLog, DiveLogWriter, LogError, schema
from mapper.logs.codec import make_header
from mapper.logs.imu_wire import imu_columns
from mapper.logs.schema import Topics
from mapper.rig import default_rig
from mapper.sonar import SonarPair

TOPIC = Topics.from_rig(default_rig()).imu
T0_NS = 1_700_000_000 * 10**9 + 123_456_789  # beyond 2^53 ns: the stamps' rounding matters


def write_imu_bag(path, rows, frame_ids=None) -> None:
    """A ROS 1 log of one sonar pair and the IMU messages ``rows``: (orientation xyzw,
    covariance[0], angular velocity, linear acceleration), 5 ms apart, written as given
    (the writer's own checks would refuse the damaged ones)."""
    rig = default_rig()
    ts = schema.typestore()
    Imu, V3 = ts.types[schema.IMU], ts.types["geometry_msgs/msg/Vector3"]
    Q = ts.types["geometry_msgs/msg/Quaternion"]
    rng = np.random.default_rng(0)
    with DiveLogWriter(path, rig, background=False) as w:
        w.write_pair(
            SonarPair(*(ping(s, T0_NS / 1e9, rng) for s in (rig.horizontal, rig.vertical)))
        )
        for k, (q, cov0, gyro, acc) in enumerate(rows):
            ns = T0_NS + 5_000_000 * k
            cov = np.zeros(9)
            cov[0] = cov0
            msg = Imu(
                header=make_header(ts, ns, frame_ids[k] if frame_ids else "imu", seq=k),
                orientation=Q(x=q[0], y=q[1], z=q[2], w=q[3]),
                orientation_covariance=cov,
                angular_velocity=V3(x=gyro[0], y=gyro[1], z=gyro[2]),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=V3(x=acc[0], y=acc[1], z=acc[2]),
                linear_acceleration_covariance=np.zeros(9),
            )
            w._put(TOPIC, schema.IMU, ns, msg)


def one_by_one(monkeypatch, path):
    with monkeypatch.context() as m:
        m.setattr(reader_module, "imu_columns", lambda raws: None)
        log = DiveLog.open(path)
        return list(log.nav()), log.dropped


def as_columns(path):
    log = DiveLog.open(path)
    return list(log.nav()), log.dropped


def assert_same(a, b) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.stamp == y.stamp
        for name in ("angular_velocity", "linear_acceleration", "orientation"):
            u, v = getattr(x, name), getattr(y, name)
            assert (u is None) == (v is None)
            if u is not None:
                assert u.dtype == v.dtype and u.shape == v.shape and np.array_equal(u, v)


component = st.floats(-60.0, 60.0, allow_nan=False)
quaternion = st.one_of(
    st.just((0.0, 0.0, 0.0, 0.0)),
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .filter(lambda q: sum(c * c for c in q) > 1e-6)
    .flatmap(
        lambda q: st.floats(0.95, 1.05).map(
            lambda s: tuple(s * c / np.sqrt(sum(v * v for v in q)) for c in q)
        )
    ),
)
row = st.tuples(
    quaternion,
    st.sampled_from([-1.0, 0.0, 1e-4]),
    st.tuples(component, component, component),
    st.tuples(*[st.floats(-200.0, 200.0, allow_nan=False)] * 3),
)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(rows=st.lists(row, min_size=1, max_size=40))
def test_columns_give_what_each_message_gives(tmp_path_factory, monkeypatch, rows):
    path = tmp_path_factory.mktemp("imu") / "imu.bag"
    write_imu_bag(path, rows)
    fast, fast_dropped = as_columns(path)
    slow, slow_dropped = one_by_one(monkeypatch, path)
    assert_same(fast, slow)
    assert fast_dropped == slow_dropped


def test_a_glitched_sample_is_dropped_and_counted_once(tmp_path, monkeypatch):
    good = ((0.0, 0.0, 0.0, 1.0), 1e-4, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8))
    too_fast = ((0.0, 0.0, 0.0, 1.0), 1e-4, (50.0, 0.0, 0.0), (500.0, 0.0, 9.8))
    not_unit = ((0.0, 0.0, 0.0, 1.2), 1e-4, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8))
    path = tmp_path / "imu.bag"
    write_imu_bag(path, [good, too_fast, good, not_unit, good])
    samples, dropped = as_columns(path)
    assert len(samples) == 3
    assert dropped == {
        f"{TOPIC}: {reader_module._WHY_GYRO}": 1,
        f"{TOPIC}: {reader_module._WHY_QUAT}": 1,
    }
    assert dropped == one_by_one(monkeypatch, path)[1]


def test_a_non_finite_sample_is_the_same_error_naming_the_message(tmp_path, monkeypatch):
    good = ((0.0, 0.0, 0.0, 1.0), 1e-4, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8))
    bad = ((0.0, 0.0, 0.0, 1.0), 1e-4, (0.0, float("nan"), 0.1), (0.0, 0.0, 9.8))
    path = tmp_path / "imu.bag"
    write_imu_bag(path, [good, good, good, bad, good])
    with pytest.raises(LogError, match="message 3 .*non-finite angular_velocity") as fast:
        as_columns(path)
    with pytest.raises(LogError) as slow:
        one_by_one(monkeypatch, path)
    assert str(fast.value) == str(slow.value)


def test_frame_names_of_different_lengths_are_read_one_by_one(tmp_path, monkeypatch):
    good = ((0.0, 0.0, 0.0, 1.0), 1e-4, (0.0, 0.0, 0.1), (0.0, 0.0, 9.8))
    path = tmp_path / "imu.bag"
    write_imu_bag(path, [good] * 4, frame_ids=["imu", "imu_link", "imu", "imu"])
    samples, _ = as_columns(path)
    assert len(samples) == 4
    assert_same(samples, one_by_one(monkeypatch, path)[0])


def test_columns_refuse_messages_that_do_not_share_one_layout():
    assert imu_columns([]) is None
    assert imu_columns([b"\x00" * 10]) is None  # shorter than the fixed part
    assert imu_columns([b"\x00" * 320, b"\x00" * 321]) is None
    # the frame name's declared length must fill the space before the fixed part
    assert imu_columns([b"\x00" * (16 + 4 + 296)]) is None
