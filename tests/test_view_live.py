"""The live view as a user's client sees it: a plain WebSocket client speaking the Foxglove
protocol subscribes to every channel of a replayed dive and decodes one message of each
(``tests/view_helpers.py``)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

from mapper.view.channels import topics  # noqa: E402
from mapper.view.decode import decode  # noqa: E402
from tests.view_helpers import replayed  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return replayed(tmp_path_factory)


def test_every_channel_is_advertised_with_its_foxglove_schema(run):
    assert {t: c["schemaName"] for t, c in run.advertised.items()} == topics()
    for c in run.advertised.values():
        assert c["encoding"] == "protobuf" and c["schemaEncoding"] == "protobuf"


def test_a_websocket_client_decodes_one_message_of_every_channel(run):
    assert set(run.first) == set(topics())
    decoded = {t: decode(n, s, p) for t, (n, s, p) in run.first.items()}
    grid = decoded["/map/voxels"]
    n_cells = grid.column_count * grid.row_count
    assert grid.frame_id == "map" and n_cells > 0 and len(grid.data) % (4 * n_cells) == 0
    values = np.frombuffer(grid.data, np.float32)
    assert np.isin(values[np.isfinite(values)], [0.0, 1.0]).all()  # free and occupied
    cloud = decoded["/cloud"]
    assert cloud.frame_id == "body" and len(cloud.data) % cloud.point_stride == 0
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "intensity"]
    tf = decoded["/tf"]
    assert [(t.parent_frame_id, t.child_frame_id) for t in tf.transforms] == [
        ("map", "body"),
        ("body", "sonar_horizontal"),
        ("body", "sonar_vertical"),
    ]
    for topic in ("/trajectory/estimated", "/trajectory/dead_reckoning", "/trajectory/truth"):
        assert decoded[topic].frame_id == "map" and len(decoded[topic].poses) >= 1
    assert "keyframes" in [e.id for e in decoded["/graph"].entities]
    for w, frame in (("h", "sonar_horizontal"), ("v", "sonar_vertical")):
        for kind in ("polar", "fan"):
            img = decoded[f"/sonar/{w}/{kind}"]
            assert img.encoding == "mono8" and len(img.data) == img.step * img.height > 0
            ann = decoded[f"/sonar/{w}/{kind}/detections"]
            pts = np.array([[p.x, p.y] for p in ann.points[0].points]).reshape(-1, 2)
            assert len(pts) and ((pts >= -1) & (pts <= [img.width, img.height])).all()
        assert decoded[f"/sonar/{w}/fan3d"].frame_id == frame


def test_the_mounts_place_each_sonar_where_the_rig_has_it(run):
    tf = decode(*run.first["/tf"])
    rig = run.pipeline.rig
    for t in tf.transforms[1:]:
        which = t.child_frame_id.removeprefix("sonar_")
        mount = rig.sonar_mount(which)
        got = [t.translation.x, t.translation.y, t.translation.z]
        assert np.allclose(got, mount[:3, 3])
