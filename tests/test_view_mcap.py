"""The view recorded to MCAP, read back with the ``mcap`` library."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("foxglove")
pytest.importorskip("mcap")

from mcap.reader import make_reader  # noqa: E402

from mapper.view.channels import topics  # noqa: E402
from mapper.view.decode import decode  # noqa: E402
from mapper.view.figure import draw, grid_cells, last_messages  # noqa: E402
from mapper.voxel import OCCUPIED  # noqa: E402
from tests.view_helpers import replayed  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return replayed(tmp_path_factory)


def test_every_channel_holds_its_schema_and_messages(run):
    with open(run.mcap, "rb") as f:
        summary = make_reader(f).get_summary()
    got = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert got == topics()
    counts = summary.statistics.channel_message_counts
    assert all(counts[c.id] >= 1 for c in summary.channels.values())
    with open(run.mcap, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            assert channel.message_encoding == "protobuf" and schema.encoding == "protobuf"
            decode(schema.name, schema.data, message.data)  # every message parses


def test_the_last_map_message_is_the_pipelines_map(run):
    grid = last_messages(run.mcap, ["/map/voxels"])["/map/voxels"]
    centres, values = grid_cells(grid)
    occupied = np.sort(centres[values == 1.0], axis=0)
    m = run.pipeline.map
    assert len(occupied) == m.stats()["occupied"] > 0
    assert np.allclose(occupied, np.sort(m.occupied_points(), axis=0), atol=1e-4)
    assert (m.occupancy(centres[values == 0.0]) != OCCUPIED).all()


def test_a_figure_is_drawn_from_the_recording(run, tmp_path):
    png = draw(run.mcap, tmp_path / "view.png")
    assert png.stat().st_size > 20_000
