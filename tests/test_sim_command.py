"""``mapper simulate``: the log it writes reads back exactly (its pings as the JPEG a real
driver records, or lossless PNG), in time order; parallel rendering gives the same frames."""

import numpy as np
import pytest

from mapper.cli import main
from mapper.logs import DiveLog
from mapper.logs.codec import decode_image, encode_image
from mapper.sim.dive import simulate_dive
from mapper.sim.scenes import Scene, make_scene


def assert_recorded(got: np.ndarray, made: np.ndarray, ping_format: str) -> None:
    """``got`` is ``made`` as the log holds it: exactly (PNG) or as its JPEG decodes, which
    was encoded in the device's column order (either way round)."""
    if ping_format == "png":
        np.testing.assert_array_equal(got, made)
        return

    def jpeg(img):
        return decode_image(encode_image(img, "jpeg"))

    assert np.array_equal(got, jpeg(made)) or np.array_equal(got, jpeg(made[:, ::-1])[:, ::-1])


@pytest.mark.parametrize("ping_format", [None, "png"])
def test_simulate_writes_a_log_that_reads_back(tmp_path, capsys, ping_format):
    out = tmp_path / "piling.bag"
    extra = [] if ping_format is None else ["--ping-format", ping_format]
    rc = main(
        ["simulate", "--scene", "piling", "--duration", "1.2", "--seed", "3", "--out", str(out)]
        + extra
    )
    fmt = ping_format or "jpeg"  # the default: what the public driver records
    assert rc == 0 and out.exists()
    assert "6 sonar pairs" in capsys.readouterr().out
    dive = simulate_dive("piling", duration_s=1.2, seed=3)
    with DiveLog.open(out) as log:
        pairs = list(log.pairs())
        nav = list(log.nav())
        gt = log.ground_truth()
        scene = log.scene()
    assert len(pairs) == dive.n_frames == 6
    for k, pair in enumerate(pairs):
        f = dive.frame(k, truth=False)
        for got, made in ((pair.horizontal, f.pair.horizontal), (pair.vertical, f.pair.vertical)):
            assert_recorded(got.intensities, made.intensities, fmt)
        assert pair.horizontal.stamp == pytest.approx(f.stamp, abs=1e-9)
        assert pair.vertical.stamp == pytest.approx(f.pair.vertical.stamp, abs=1e-9)
    assert len(nav) == len(dive.imu) + len(dive.dvl) + len(dive.depth)
    stamps = [s.stamp for s in nav]
    assert stamps == sorted(stamps)
    assert len(gt) == len(dive.ground_truth)
    np.testing.assert_allclose(gt[10].position, dive.ground_truth[10].position)
    assert Scene.from_dict(scene) == make_scene("piling")
    assert scene["rig"]["pitch_deg"] == pytest.approx(20.0)
    assert scene["dive"]["seed"] == 3


def test_simulate_user_errors_are_one_line(tmp_path, capsys):
    out = tmp_path / "x.bag"
    out.write_bytes(b"")
    assert main(["simulate", "--duration", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "exists already" in err and "--force" in err and "Traceback" not in err
    assert main(["simulate", "--duration", "-3", "--out", str(tmp_path / "y.bag")]) == 2
    assert "--duration" in capsys.readouterr().err
    assert main(["simulate", "--duration", "1", "--out", str(tmp_path / "y.txt")]) == 2
    assert ".bag" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["simulate", "--scene", "reef", "--out", str(tmp_path / "z.bag")])


def test_parallel_frames_equal_sequential_frames():
    dive = simulate_dive("bop", duration_s=1.0, seed=2)
    seq = list(dive.frames(workers=1))
    par = list(dive.frames(workers=2))
    assert [f.index for f in par] == list(range(dive.n_frames))
    for a, b in zip(seq, par, strict=True):
        np.testing.assert_array_equal(a.pair.horizontal.intensities, b.pair.horizontal.intensities)
        np.testing.assert_array_equal(a.truth_v.elevation, b.truth_v.elevation)
        np.testing.assert_array_equal(a.T_map_body_v, b.T_map_body_v)
