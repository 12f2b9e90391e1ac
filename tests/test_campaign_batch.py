"""``mapper batch``: dives reconstructed as Dask tasks equal dives reconstructed alone; the
campaign resumes, survives a bad log, and runs on an existing cluster through its address.

The tests share one cluster: the LocalCluster that ``run_batch`` starts by default
(:func:`connect` without an address), reached through its address as ``--scheduler`` does;
after the Client exists the code path is the same. Its workers import the whole pipeline
(seconds each), so everything that needs them is one test: pytest-xdist, which may hand the
tests of a module to both of its workers, never starts the cluster twice.
"""

from __future__ import annotations

import importlib
import json
import math
import multiprocessing
import os
import socket
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from mapper.campaign import CampaignError
from mapper.campaign.batch import (
    BatchSummary,
    DiveOutcome,
    _task_fields,
    connect,
    dive_names,
    reconstruct_dive,
    run_batch,
    summary_table,
)
from mapper.campaign.manifest import MANIFEST_FILE, Manifest, sha256_of
from mapper.cli import main

DIVE_S = 1.0  # 5 sonar frames: enough for a map, a trajectory and accuracy figures


@pytest.fixture(scope="module")
def cluster():
    """Two single-threaded workers, as ``mapper batch --workers 2`` starts them."""
    with connect(None, 2) as (client, address):
        # The workers import the pipeline while this process simulates the dives.
        warm = [
            client.submit(importlib.import_module, "mapper.reconstruct", workers=[w], pure=False)
            for w in client.nthreads()
        ]
        yield client, address
        del warm


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> tuple[Path, Path, Path]:
    """Two short piling dives, and a truncated copy of the first."""
    from mapper.sim.dive import simulate_dive
    from mapper.sim.record import write_dive

    root = tmp_path_factory.mktemp("logs")
    paths = []
    for name, seed in (("dive_a", 1), ("dive_b", 2)):
        paths.append(root / f"{name}.bag")
        write_dive(simulate_dive("piling", duration_s=DIVE_S, seed=seed), paths[-1])
    broken = root / "broken.bag"
    data = paths[0].read_bytes()
    broken.write_bytes(data[: len(data) // 2])
    return paths[0], paths[1], broken


def _occupied(map_path: Path) -> np.ndarray:
    from mapper.voxel import OccupancyMap

    pts = OccupancyMap.load(map_path).occupied_points()
    return pts[np.lexsort(pts.T[::-1])]


def _files(folder: Path) -> dict[str, int]:
    """Every file under ``folder`` and its modification time (ns)."""
    return {
        p.relative_to(folder).as_posix(): p.stat().st_mtime_ns
        for p in folder.rglob("*")
        if p.is_file()
    }


def _rows(text: str) -> dict[str, list[str]]:
    """The summary table's cells by dive name (the rows between the header and the
    failures' errors or the total)."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("dive "))
    rows = {}
    for line in lines[start + 1 :]:
        if line.startswith("failed: ") or " dives: " in line:
            break
        rows[line.split()[0]] = line.split()[1:]
    return rows


def test_a_batch_equals_its_dives_alone_survives_a_bad_log_and_resumes(
    cluster, logs, tmp_path, capsys
):
    client, address = cluster
    dive_a, dive_b, broken = logs
    # Each local worker has its own core (where the machine has two).
    cores = sorted(os.sched_getaffinity(0))
    pinned = sorted(tuple(c) for c in client.run(lambda: sorted(os.sched_getaffinity(0))).values())
    assert all(len(c) == 1 for c in pinned)
    if len(cores) >= 2:
        assert len(set(pinned)) == 2
    out = tmp_path / "campaign"
    # This process loads the pipeline, then reconstructs dive_b alone, beside the cluster's
    # work: with the campaign's two dives first, with the one the command reprocesses then.
    with ThreadPoolExecutor(1) as side:
        pipeline = side.submit(importlib.import_module, "mapper.reconstruct")
        summary = run_batch([dive_a, dive_b, broken], out, scheduler=address, progress=False)
        assert [d.name for d in summary.dives] == ["dive_a", "dive_b", "broken"]
        assert (summary.workers, summary.scheduler) == (2, address)
        first, second, bad = summary.dives
        assert (first.status, second.status, bad.status) == ("done", "done", "failed")
        assert (second.log, second.out_dir) == (dive_b, out / "dive_b")
        assert not np.array_equal(
            _occupied(first.out_dir / "map.vmap"), _occupied(second.out_dir / "map.vmap")
        )

        # The corrupt log fails with its reader's one-line message; the others are done.
        assert bad.error.startswith("LogError: ") and "truncated" in bad.error
        assert "\n" not in bad.error
        manifest = json.loads((out / MANIFEST_FILE).read_text())["dives"]
        assert (manifest["broken"]["status"], manifest["broken"]["error"]) == ("failed", bad.error)
        assert manifest["dive_b"]["fingerprint"]["log_sha256"] == sha256_of(dive_b)

        # Again: both dives are current, so nothing is touched and no cluster is needed.
        before = {d: _files(out / d) for d in ("dive_a", "dive_b")}
        again = run_batch([dive_a, dive_b], out, progress=False)
        assert [d.status for d in again.dives] == ["skipped", "skipped"]
        assert (again.workers, again.scheduler) == (0, "")
        assert (again.dives[1].frames, again.dives[1].mae_cm) == (second.frames, second.mae_cm)
        assert again.dives[1].wall_s == 0.0
        assert {d: _files(out / d) for d in before} == before

        reconstruct = pipeline.result().reconstruct
        alone = side.submit(reconstruct, dive_b, tmp_path / "alone", progress=False, processes=1)
        # The command, on the running cluster through its address: a changed config
        # reprocesses the dive, the bad log fails again, and the exit code says so.
        coarse = tmp_path / "coarse.toml"
        coarse.write_text("[map]\nresolution = 0.2\n")
        batch = ["batch", "--out", str(out), "--scheduler", address, "--config", str(coarse)]
        assert main([*batch, "--quiet", str(dive_a), str(broken)]) == 1
        alone = alone.result()
    text = capsys.readouterr().out
    rows = _rows(text)
    assert rows["dive_a"][0] == "done" and int(rows["dive_a"][1]) > 0
    assert math.isfinite(float(rows["dive_a"][3]))
    assert rows["broken"][:2] == ["failed", "-"]
    assert f"failed: broken: {bad.error}" in text
    assert "2 dives: 1 done, 0 skipped, 1 failed" in text and address in text
    assert (out / "dive_a" / "map.vmap").stat().st_mtime_ns != before["dive_a"]["map.vmap"]
    fingerprint = Manifest.load(out).dives["dive_a"]["fingerprint"]
    assert fingerprint["config_sha256"] == sha256_of(coarse)
    assert main([*batch, "--quiet", str(dive_a)]) == 0
    assert _rows(capsys.readouterr().out)["dive_a"][0] == "skipped"

    # A dive of the batch is the dive reconstructed alone on as many cores: the same files,
    # the same trajectories to the byte and the same occupied voxels.
    assert (second.frames, second.points) == (alone.frames, alone.points) and second.frames > 0
    assert second.mae_cm == pytest.approx(alone.metrics["mae_cm"])
    assert second.ate_m == pytest.approx(alone.metrics["ate_rmse_m"])
    assert set(_files(second.out_dir)) == set(_files(alone.out_dir))
    for name in ("trajectory.tum", "trajectory_dead_reckoning.tum"):
        assert (second.out_dir / name).read_bytes() == (alone.out_dir / name).read_bytes()
    occupied = _occupied(second.out_dir / "map.vmap")
    assert len(occupied) and np.array_equal(occupied, _occupied(alone.out_dir / "map.vmap"))

    # The cluster is the user's: it is still running. Its workers may start processes, as
    # a task on several cores (--threads-per-task) does.
    def child_exit_code() -> tuple[bool, int]:  # sent by value: the workers need no tests
        import multiprocessing

        proc = multiprocessing.get_context("spawn").Process(target=abs, args=(0,))
        proc.start()
        proc.join()
        return multiprocessing.current_process().daemon, proc.exitcode

    assert client.submit(child_exit_code, pure=False).result(timeout=60) == (False, 0)


def test_a_daemonic_worker_refuses_a_task_on_several_cores(monkeypatch, tmp_path):
    monkeypatch.setattr(multiprocessing.current_process(), "daemon", True)
    fields = reconstruct_dive(tmp_path / "x.bag", tmp_path / "x", None, None, 2, True)
    assert (
        fields["status"] == "failed" and "DASK_DISTRIBUTED__WORKER__DAEMON=False" in fields["error"]
    )


def test_dive_names_tell_logs_with_one_name_apart():
    assert dive_names([Path("/a/d07.bag"), Path("/a/d08.bag")]) == ["d07", "d08"]
    assert dive_names([Path("/s/day1/dive.bag"), Path("/s/day2/dive.bag")]) == [
        "day1_dive",
        "day2_dive",
    ]
    assert dive_names([Path("/x/a/dive.bag"), Path("/y/a/dive.bag"), Path("/z.bag")]) == [
        "x_a_dive",
        "y_a_dive",
        "z",
    ]
    assert dive_names([Path("/a/dive.bag"), Path("/a/dive.mcap")]) == ["dive", "dive-2"]
    assert dive_names([Path("/a/manifest.json.bag")]) == ["manifest.json-2"]


def test_a_worker_that_dies_is_a_failed_dive():
    from distributed import KilledWorker

    class Died:
        def result(self):
            raise KilledWorker("reconstruct-x", "tcp://127.0.0.1:1", 3)

    fields = _task_fields(Died())
    assert fields["status"] == "failed" and fields["error"].startswith("KilledWorker: ")


def test_summary_table_lists_every_dive_and_the_errors():
    dive = DiveOutcome("d1", Path("d1.bag"), Path("out/d1"), "done", None, 10, 500, 3.2, 0.05, 2.5)
    bad = DiveOutcome(
        "d2", Path("d2.bag"), Path("out/d2"), "failed", "LogError: x", 0, 0, None, None, 0.1
    )
    text = summary_table(BatchSummary([dive, bad], 3.0, 2, "tcp://127.0.0.1:8786"))
    lines = text.splitlines()
    assert lines[0].split() == "dive status frames points MAE cm ATE m wall s".split()
    assert lines[1].split() == ["d1", "done", "10", "500", "3.20", "0.050", "2.5"]
    assert lines[2].split() == ["d2", "failed", "-", "-", "-", "-", "0.1"]
    assert "failed: d2: LogError: x" in lines
    assert (
        lines[-1]
        == "2 dives: 1 done, 0 skipped, 1 failed in 3.0 s on 2 workers (tcp://127.0.0.1:8786)"
    )


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bad_arguments_name_the_argument(tmp_path, capsys, monkeypatch):
    import mapper.campaign.batch as batch

    log = tmp_path / "dive.bag"
    log.write_bytes(b"any bytes: the arguments are checked first")
    a_file = tmp_path / "file"
    a_file.write_text("")
    monkeypatch.setattr(batch, "CONNECT_TIMEOUT_S", 1.0)
    out = ["--out", str(tmp_path / "o")]
    nowhere = f"tcp://127.0.0.1:{_closed_port()}"
    cases = [
        ([str(tmp_path / "missing.bag"), *out], "DIVE: "),
        ([str(log), str(log), *out], "given twice"),
        ([str(log), "--out", str(a_file)], "--out: "),
        ([str(log), *out, "--threads-per-task", "0"], "--threads-per-task: "),
        ([str(log), *out, "--workers", "2", "--scheduler", nowhere], "--workers: "),
        ([str(log), *out, "--scheduler", nowhere], "--scheduler: "),
    ]
    for argv, expected in cases:
        assert main(["batch", *argv, "--quiet"]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("mapper: error: ") and expected in err and "\n" not in err, err
    with pytest.raises(CampaignError, match="no dive log"):
        run_batch([], tmp_path / "o")


def test_a_folder_the_campaign_did_not_write_is_never_replaced(tmp_path):
    log = tmp_path / "logs" / "dive.bag"
    log.parent.mkdir()
    log.write_bytes(b"a log")
    (tmp_path / "dive").mkdir()
    (tmp_path / "dive" / "notes.txt").write_text("the pilot's")
    with pytest.raises(CampaignError, match="does not list it"):
        run_batch([log], tmp_path, progress=False)
    assert (tmp_path / "dive" / "notes.txt").read_text() == "the pilot's"


def test_a_manifest_of_something_else_is_refused(tmp_path):
    (tmp_path / MANIFEST_FILE).write_text('{"format": 99}')
    with pytest.raises(CampaignError, match="not a manifest written by mapper batch"):
        Manifest.load(tmp_path)
    (tmp_path / MANIFEST_FILE).write_text("{")
    with pytest.raises(CampaignError, match="move it away"):
        Manifest.load(tmp_path)


def test_a_second_campaign_on_one_folder_is_refused(tmp_path):
    with Manifest.locked(tmp_path):
        with pytest.raises(CampaignError, match="another mapper batch is running"):
            with Manifest.locked(tmp_path):
                pass
    with Manifest.locked(tmp_path) as manifest:  # free again
        assert manifest.dives == {}


def test_settings_default_and_code_version():
    import mapper
    from mapper.campaign.manifest import code_version, settings_digest

    assert settings_digest(None) == "default"
    assert code_version().startswith(f"{mapper.__version__}+")


def test_a_ros2_bag_folder_is_hashed_file_by_file(tmp_path):
    bag = tmp_path / "dive_ros2"
    bag.mkdir()
    (bag / "metadata.yaml").write_text("rosbag2_bagfile_information: {}")
    (bag / "dive_0.db3").write_bytes(b"\0" * 10)
    first = sha256_of(bag)
    (bag / "dive_0.db3").write_bytes(b"\0" * 9 + b"\1")
    assert sha256_of(bag) != first
    assert dive_names([bag]) == ["dive_ros2"]
