"""Meshes coloured by frames or intensity, points with their uncertainty, and the
``mapper export`` command's answers to bad input."""

from __future__ import annotations

import numpy as np
import pytest
from export_helpers import wall_map

from mapper._open3d import o3d
from mapper.cli import main
from mapper.export import ExportError
from mapper.export.formats import ExportOptions, export_map
from mapper.voxel import MapConfig, OccupancyMap


def _wall(y_lo: float, y_hi: float, step: float = 0.04) -> np.ndarray:
    ys, zs = np.meshgrid(np.arange(y_lo, y_hi, step), np.arange(-0.6, 0.6, step))
    return np.column_stack([np.full(ys.size, 3.0), ys.ravel(), zs.ravel()])


@pytest.fixture(scope="module")
def half_seen_twice() -> OccupancyMap:
    """A wall at x = 3 m: its y < 0 half in one frame, its y > 0 half in two."""
    m = OccupancyMap(MapConfig(resolution=0.1))
    m.integrate_frame(0, np.eye(4), _wall(-1.0, 1.0))
    m.integrate_frame(1, np.eye(4), _wall(0.02, 1.0))
    return m


def _viridis(x: float) -> np.ndarray:
    from matplotlib import colormaps

    return np.asarray(colormaps["viridis"](x)[:3])


def _halves(mesh) -> tuple[np.ndarray, np.ndarray]:
    v, c = np.asarray(mesh.vertices), np.asarray(mesh.vertex_colors)
    assert len(c) == len(v) > 100
    return c[v[:, 1] < -0.3], c[v[:, 1] > 0.3]


@pytest.mark.parametrize("fmt", ["mesh-ply", "mesh-obj"])
def test_mesh_coloured_by_frames(half_seen_twice, tmp_path, fmt):
    out = tmp_path / f"mesh.{fmt[5:]}"
    export_map(half_seen_twice, fmt, out, ExportOptions(colour="frames"))
    once, twice = _halves(o3d.io.read_triangle_mesh(str(out)))
    np.testing.assert_allclose(once, np.tile(_viridis(0.0), (len(once), 1)), atol=2 / 255)
    np.testing.assert_allclose(twice, np.tile(_viridis(1.0), (len(twice), 1)), atol=2 / 255)


def test_mesh_coloured_by_intensity(half_seen_twice, tmp_path):
    cloud = tmp_path / "cloud.ply"
    pts = _wall(-1.0, 1.0)
    grey = np.where(pts[:, 1] < 0, 40.0, 220.0) / 255.0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pc.colors = o3d.utility.Vector3dVector(np.repeat(grey[:, None], 3, axis=1))
    o3d.io.write_point_cloud(str(cloud), pc)
    out = tmp_path / "mesh.ply"
    export_map(half_seen_twice, "mesh-ply", out, ExportOptions(colour="intensity", cloud=cloud))
    dark, bright = _halves(o3d.io.read_triangle_mesh(str(out)))
    np.testing.assert_allclose(dark, np.tile(_viridis(0.0), (len(dark), 1)), atol=2 / 255)
    np.testing.assert_allclose(bright, np.tile(_viridis(1.0), (len(bright), 1)), atol=2 / 255)


def test_colour_sources_are_checked(half_seen_twice, tmp_path):
    m = half_seen_twice
    with pytest.raises(
        ExportError, match="colour: the map file keeps no intensities; pass --cloud"
    ):
        export_map(m, "mesh-ply", tmp_path / "a.ply", ExportOptions(colour="intensity"))
    with pytest.raises(ExportError, match="colour: STL keeps no vertex colours"):
        export_map(m, "mesh-stl", tmp_path / "a.stl", ExportOptions(colour="frames"))
    with pytest.raises(ExportError, match="cloud: .* does not exist"):
        export_map(
            m,
            "mesh-ply",
            tmp_path / "a.ply",
            ExportOptions(colour="intensity", cloud=tmp_path / "no.ply"),
        )
    raycast = OccupancyMap(MapConfig(resolution=0.1))
    raycast.insert_pointcloud(_wall(-1.0, 1.0), np.zeros(3))
    with pytest.raises(ExportError, match="colour: the map keeps no frames"):
        export_map(raycast, "mesh-ply", tmp_path / "a.ply", ExportOptions(colour="frames"))
    assert not list(tmp_path.iterdir())


def test_points_carry_probability_and_observations(half_seen_twice, tmp_path):
    m = half_seen_twice
    out = tmp_path / "points.ply"
    export_map(m, "points", out)
    pc = o3d.t.io.read_point_cloud(str(out))
    xyz = pc.point.positions.numpy()
    prob = pc.point["probability"].numpy().ravel()
    obs = pc.point["observations"].numpy().ravel()
    assert len(xyz) == len(m.occupied_points())
    np.testing.assert_allclose(prob, m.probability(xyz), atol=1e-7)
    twice, once = xyz[:, 1] > 0.1, xyz[:, 1] < -0.1
    assert (obs[twice] == 2).all() and (obs[once] == 1).all()
    assert (prob[twice] > prob[once].max()).all()


def test_an_empty_map_exports_a_valid_empty_cloud(tmp_path):
    out = tmp_path / "empty.ply"
    export_map(OccupancyMap(), "points", out)
    data = out.read_bytes()
    assert b"element vertex 0\n" in data and b"property float probability\n" in data
    assert len(o3d.io.read_point_cloud(str(out)).points) == 0


@pytest.fixture(scope="module")
def map_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "map.vmap"
    wall_map().save(path)
    return path


def test_cli_writes_a_bt_file(map_file, tmp_path, capsys):
    out = tmp_path / "map.bt"
    assert main(["export", str(map_file), "--format", "bt", "--out", str(out)]) == 0
    assert out.read_bytes().startswith(b"# Octomap OcTree binary file")
    assert "wrote" in capsys.readouterr().out
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left


@pytest.mark.parametrize(
    "args, message",
    [
        (["--format", "bt", "--out", "{tmp}/missing/map.bt"], "out: folder .* does not exist"),
        (["--format", "bt", "--out", "{tmp}/map.ot"], "out: format 'bt' writes a .bt file"),
        (["--format", "occupancy-png", "--out", "{tmp}/s.png"], "depth: format 'occupancy-png'"),
        (
            ["--format", "esdf-png", "--depth", "90", "--out", "{tmp}/s.png"],
            "depth: 90 m is outside",
        ),
        (["--format", "bt", "--trajectory", "t.tum", "--out", "{tmp}/m.bt"], "trajectory: only"),
    ],
)
def test_cli_bad_options_name_the_field(map_file, tmp_path, capsys, args, message):
    argv = ["export", str(map_file), *(a.replace("{tmp}", str(tmp_path)) for a in args)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("mapper: error: ") and len(err.strip().splitlines()) == 1
    import re

    assert re.search(message, err), err


def test_cli_unknown_format_and_bad_map_files(map_file, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["export", str(map_file), "--format", "vtk", "--out", str(tmp_path / "m.vtk")])
    assert e.value.code == 2 and "invalid choice: 'vtk'" in capsys.readouterr().err
    assert (
        main(
            [
                "export",
                str(tmp_path / "none.vmap"),
                "--format",
                "bt",
                "--out",
                str(tmp_path / "m.bt"),
            ]
        )
        == 2
    )
    assert "map: " in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.vmap"
    data = bytearray(map_file.read_bytes())
    data[-10] ^= 0xFF
    corrupt.write_bytes(bytes(data))
    assert main(["export", str(corrupt), "--format", "bt", "--out", str(tmp_path / "m.bt")]) == 2
    assert "checksum mismatch" in capsys.readouterr().err
    assert not (tmp_path / "m.bt").exists()
