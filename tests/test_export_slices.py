"""Horizontal slices: the occupancy layer at a depth (map_server map, PNG, OccupancyGrid)
and the distance slice (PNG, .npz) agree with the map's own queries."""

from __future__ import annotations

import numpy as np
import pytest
from export_helpers import wall_map
from PIL import Image

from mapper.export import ExportError
from mapper.export import slice_files as sf
from mapper.export.formats import ExportOptions, export_map
from mapper.export.slices import distance_slice, occupancy_slice

DEPTH = 2.5


@pytest.fixture(scope="module")
def m():
    return wall_map()


def test_occupancy_slice_is_the_layer_at_minus_depth(m):
    s = occupancy_slice(m, DEPTH)
    g = s.grid
    assert g.z == pytest.approx((np.floor(-DEPTH / g.resolution) + 0.5) * g.resolution)
    centres = g.centres()
    assert (m.occupancy(centres).reshape(g.ny, g.nx) == s.states).all()
    assert set(np.unique(s.states)) == {-1, 0, 1}
    # the grid covers the x-y extent of every known voxel
    keys, _ = m.known_voxels()
    assert g.origin_x == pytest.approx(keys[:, 0].min() * g.resolution)
    assert g.nx == keys[:, 0].max() - keys[:, 0].min() + 1


@pytest.mark.parametrize("depth", [0.5, 40.0, float("nan")])
def test_a_depth_outside_the_map_is_refused(m, depth, tmp_path):
    with pytest.raises(ExportError, match="depth: "):
        export_map(m, "occupancy-png", tmp_path / "s.png", ExportOptions(depth=depth))
    assert not list(tmp_path.iterdir())


def test_slice_formats_need_a_depth(m, tmp_path):
    with pytest.raises(ExportError, match="depth: format 'esdf-npz' is a horizontal slice"):
        export_map(m, "esdf-npz", tmp_path / "d.npz")


def test_map_server_pair_and_png(m, tmp_path):
    s = occupancy_slice(m, DEPTH)
    export_map(m, "occupancy-grid", tmp_path / "slice.yaml", ExportOptions(depth=DEPTH))
    export_map(m, "occupancy-png", tmp_path / "slice.png", ExportOptions(depth=DEPTH))
    text = (tmp_path / "slice.yaml").read_text()
    assert "image: slice.pgm\n" in text and "mode: trinary\n" in text
    assert f"origin: [{s.grid.origin_x:.9g}, {s.grid.origin_y:.9g}, 0.0]" in text
    pgm = Image.open(tmp_path / "slice.pgm")
    assert (
        pgm.format == "PPM"
        and pgm.mode == "L"
        and (tmp_path / "slice.pgm").read_bytes()[:2] == b"P5"
    )
    png = Image.open(tmp_path / "slice.png")
    for img in (np.asarray(pgm), np.asarray(png)):
        assert img.shape == (s.grid.ny, s.grid.nx)
        flipped = img[::-1]  # image row 0 is the northern edge
        assert (flipped[s.states == 1] == sf.PGM_OCCUPIED).all()
        assert (flipped[s.states == 0] == sf.PGM_FREE).all()
        assert (flipped[s.states == -1] == sf.PGM_UNKNOWN).all()


def test_distance_npz_gives_the_map_distance_at_every_cell(m, tmp_path):
    out = tmp_path / "d.npz"
    export_map(m, "esdf-npz", out, ExportOptions(depth=DEPTH, max_distance=0.5))
    z = np.load(out)
    d = z["distance"]
    res, (x0, y0) = float(z["resolution"]), z["origin"]
    iy, ix = np.indices(d.shape)
    pts = np.c_[
        x0 + (ix.ravel() + 0.5) * res, y0 + (iy.ravel() + 0.5) * res, np.full(d.size, z["z"])
    ]
    expected, _, _ = m.distance(pts, 0.5)
    np.testing.assert_allclose(d.ravel(), expected, atol=1e-6)
    assert float(z["depth"]) == DEPTH and float(z["max_distance"]) == 0.5
    assert d.min() == 0.0 and d.max() == 0.5  # obstacles in the layer, and capped space
    assert (m.occupancy(pts)[d.ravel() == 0] == 1).all()


def test_distance_npy_holds_the_same_array_with_its_grid_beside(m, tmp_path):
    import json

    opts = ExportOptions(depth=DEPTH, max_distance=0.5)
    export_map(m, "esdf-npz", tmp_path / "d.npz", opts)
    export_map(m, "esdf-npy", tmp_path / "d.npy", opts)
    z, d = np.load(tmp_path / "d.npz"), np.load(tmp_path / "d.npy")
    np.testing.assert_array_equal(d, z["distance"])
    meta = json.loads((tmp_path / "d.json").read_text())
    assert meta["origin"] == z["origin"].tolist() and meta["resolution"] == float(z["resolution"])
    assert meta["depth"] == DEPTH and meta["shape"] == list(d.shape)
    with pytest.raises(ExportError, match=r"\.npy"):
        export_map(m, "esdf-npy", tmp_path / "d.npz", opts)


def test_distance_png_and_unknown_as_occupied(m, tmp_path):
    s = distance_slice(m, DEPTH, 0.5)
    cautious = distance_slice(m, DEPTH, 0.5, unknown_as_occupied=True)
    assert (cautious.distance <= s.distance + 1e-6).all()
    assert (cautious.distance < s.distance).any()
    export_map(m, "esdf-png", tmp_path / "d.png", ExportOptions(depth=DEPTH, max_distance=0.5))
    img = np.asarray(Image.open(tmp_path / "d.png"))
    assert img.shape == (s.grid.ny, s.grid.nx, 3)
    np.testing.assert_array_equal(img, sf.distance_image(s))
    # nearer obstacles are darker in viridis
    flat = img[::-1].reshape(-1, 3).astype(int).sum(axis=1)
    near, far = s.distance.ravel() == 0, s.distance.ravel() == 0.5
    assert flat[near].max() < flat[far].min()


def test_max_distance_is_checked(m):
    with pytest.raises(ExportError, match="max_distance: "):
        distance_slice(m, DEPTH, -1.0)
