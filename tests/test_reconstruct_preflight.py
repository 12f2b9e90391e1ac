"""Logs the pipeline cannot use, through ``mapper inspect`` and ``mapper reconstruct``.

Glitched navigation samples are dropped and counted; a log without a usable IMU stream is
flagged by inspect and refused by reconstruct in one line before any work; ground truth
that is not a rotation is refused; an empty result is files, not a crash.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_logs import ping, small_rig

from mapper.cli import main
from mapper.logs import DiveLog, DiveLogWriter
from mapper.logs.preflight import navigation_problems
from mapper.measurements import DepthSample, ImuSample, PoseSample
from mapper.sonar import SonarPair

RIG = small_rig()
LEVEL = np.array([0.0, 0.0, 0.0, 1.0])


def write_log(
    path,
    *,
    imu=True,
    depth=False,
    imu_backwards=False,
    glitch=None,
    gt_orientation=None,
    v_offset=0.0,
    imu_start=0.0,
):
    rng = np.random.default_rng(1)
    with DiveLogWriter(path, RIG) as w:
        for k in range(5):
            w.write_pair(
                SonarPair(
                    ping(RIG.horizontal, k / 5, rng), ping(RIG.vertical, k / 5 + v_offset, rng)
                )
            )
        for k in range(20):
            t = imu_start + ((19 - k) / 20 if imu_backwards else k / 20)
            gyro, q = np.full(3, 0.01), LEVEL
            if glitch == "gyro" and k == 7:
                gyro = np.array([1e300, 0.0, 0.0])
            if glitch == "quat" and k == 7:
                q = np.array([0.0, 0.0, 0.0, 2.0])
            if imu:
                w.write_imu(ImuSample(t, gyro, np.array([0, 0, 9.8]), q))
            if depth:
                w.write_depth(DepthSample(t, 1.0, 111_325.0))
        if gt_orientation is not None:
            for k in range(3):
                w.write_ground_truth(
                    PoseSample(k / 5, np.zeros(3), np.asarray(gt_orientation), None)
                )


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code: int, err: str, *needles: str) -> None:
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("mapper: error:"), err
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.parametrize("glitch", ["gyro", "quat"])
def test_one_glitched_imu_sample_is_dropped_and_counted(tmp_path, capsys, glitch):
    path = tmp_path / f"{glitch}.bag"
    write_log(path, glitch=glitch)
    code, out, err = run_cli(capsys, "inspect", path, "--check")
    assert code == 0, err
    assert "check: 19 nav samples" in out
    field = "angular_velocity" if glitch == "gyro" else "orientation"
    line = next(line for line in out.splitlines() if "dropped" in line)
    assert "dropped 1 nav samples" in line and RIG.imu.topic in line and field in line
    assert "cannot reconstruct" not in out
    with DiveLog.open(path, RIG) as log:
        imu = list(log.nav())
        assert len(imu) == 19 and all(abs(np.linalg.norm(s.orientation) - 1) < 1e-9 for s in imu)


CASES = {
    # name: (writer options, words the one line must hold)
    "no imu topic": ({"imu": False, "depth": True}, ["no messages on the imu topic", "--rig"]),
    "sonar only": ({"imu": False}, ["no messages on the imu topic", RIG.imu.topic, "--rig"]),
    "imu stamps backwards": ({"imu_backwards": True}, ["stamps run backwards", RIG.imu.topic]),
    "imu after the sonar": ({"imu_start": 5.0}, ["after the last sonar ping", "nav_time_offset_s"]),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_unusable_navigation_is_flagged_and_refused_before_work(tmp_path, capsys, case):
    options, needles = CASES[case]
    path = tmp_path / "log.bag"
    write_log(path, **options)
    code, out, err = run_cli(capsys, "inspect", path)
    assert code == 0 and err == ""
    flagged = [line for line in out.splitlines() if line.startswith("cannot reconstruct:")]
    assert len(flagged) == 1 and all(n in flagged[0] for n in needles), out
    out_dir = tmp_path / "out"
    code, out, err = run_cli(capsys, "reconstruct", path, "--out", out_dir, "--quiet")
    assert_one_line_error(code, err, str(path), *needles)
    assert not out_dir.exists()  # refused before any work


def test_a_single_imu_sample_is_not_called_a_backwards_clock(tmp_path, capsys):
    # inspect said "stamps run backwards (0 of 1 samples are not later than an earlier
    # one ...)" and reconstruct refused a log the pipeline can place frames with
    path = tmp_path / "one-imu.bag"
    rng = np.random.default_rng(1)
    with DiveLogWriter(path, RIG) as w:
        for k in range(2):
            w.write_pair(
                SonarPair(ping(RIG.horizontal, k / 5, rng), ping(RIG.vertical, k / 5, rng))
            )
        w.write_imu(ImuSample(0.0, np.zeros(3), np.array([0, 0, 9.8]), LEVEL))
    with DiveLog.open(path, RIG) as log:
        assert navigation_problems(log) == []
    code, out, err = run_cli(capsys, "inspect", path)
    assert code == 0 and "cannot reconstruct" not in out, out


@pytest.mark.parametrize("q", [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0]])
def test_ground_truth_that_is_not_a_rotation_is_refused(tmp_path, capsys, q):
    path = tmp_path / "gt.bag"
    write_log(path, gt_orientation=q)
    code, _, err = run_cli(capsys, "inspect", path, "--check")
    assert_one_line_error(
        code, err, str(path), RIG.ground_truth.topic, "message 0", "pose.pose.orientation"
    )


def test_no_pair_placed_is_one_line_not_a_crash(tmp_path, capsys):
    # The vertical pings are 10 s off the horizontal ones: far beyond the pairing slop.
    path = tmp_path / "unpaired.bag"
    write_log(path, v_offset=10.0)
    code, _, err = run_cli(capsys, "reconstruct", path, "--out", tmp_path / "o", "--quiet")
    assert_one_line_error(code, err, str(path), "no frame was placed", "mapper inspect --check")


def test_frames_without_points_give_valid_empty_files(tmp_path, capsys):
    # Noise images with the default rig's geometry: frames are placed, no point is fused.
    path = tmp_path / "noise.bag"
    write_log(path)
    out_dir = tmp_path / "out"
    code, out, err = run_cli(capsys, "reconstruct", path, "--out", out_dir, "--quiet")
    assert code == 0, err
    assert "frames        5" in out and "points        0" in out
    assert (out_dir / "cloud.ply").read_text().splitlines()[2] == "element vertex 0"
    assert not (out_dir / "mesh.ply").exists()
    report = (out_dir / "report.md").read_text()
    assert "no voxel is occupied" in report and "nav samples dropped" in report
    assert (out_dir / "map.vmap").exists() and (out_dir / "trajectory.tum").exists()
