"""Many dive logs reconstructed as tasks on Dask distributed: the ``mapper batch`` job.

Each dive is one task that runs :func:`mapper.reconstruct.reconstruct` into ``DIR/<name>/``,
exactly as ``mapper reconstruct LOG --out DIR/<name>`` would. The tasks run on a
``LocalCluster`` of this machine's cores, or on an existing cluster given by its scheduler's
address; once the ``Client`` exists the two take the same path. This process (the client)
checks the arguments, decides which dives are still current and are skipped
(:mod:`mapper.campaign.manifest`), submits the others, and rewrites ``DIR/manifest.json`` as
each one completes. A dive that fails, or whose worker dies, is recorded with its one-line
error; the campaign goes on.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import math
import multiprocessing
import os
import shutil
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING

from tqdm import tqdm

from mapper.campaign import CampaignError
from mapper.campaign.manifest import (
    LOCK_FILE,
    MANIFEST_FILE,
    Fingerprint,
    Manifest,
    code_version,
    settings_digest,
    sha256_of,
)

if TYPE_CHECKING:  # the pipeline loads in seconds: imported where a dive is reconstructed
    from mapper.pipeline import PipelineConfig
    from mapper.rig import Rig

#: How long to wait for the scheduler at ``--scheduler`` before giving up (s).
CONNECT_TIMEOUT_S = 10.0


@dataclass
class DiveOutcome:
    """One dive of a campaign. ``status`` is ``"done"`` (reconstructed now), ``"skipped"``
    (current in the manifest: the figures are the recorded ones, ``wall_s`` is 0) or
    ``"failed"`` (``error`` is ``"Type: message"``, one line). ``mae_cm`` (cm, against the
    true surface) and ``ate_m`` (ATE RMSE, m) are None without ground truth."""

    name: str
    log: Path
    out_dir: Path
    status: str
    error: str | None
    frames: int
    points: int
    mae_cm: float | None
    ate_m: float | None
    wall_s: float
    cpu_s: float = 0.0  # the task's CPU time (s), 0 when not measured


@dataclass
class BatchSummary:
    """A campaign's outcome: the dives in the order given, the campaign's wall time (s), the
    number of workers and the scheduler's address (empty, and 0 workers, when every dive was
    skipped and no cluster was needed)."""

    dives: list[DiveOutcome]
    wall_s: float
    workers: int
    scheduler: str

    @property
    def failed(self) -> list[DiveOutcome]:
        return [d for d in self.dives if d.status == "failed"]


@dataclass
class _Job:
    name: str
    log: Path
    out_dir: Path
    fingerprint: Fingerprint | None = None


def _stem(path: Path) -> str:
    # a ROS 2 bag may be a folder, whose name is the dive's even with a dot in it
    return path.name if path.is_dir() else path.stem


def dive_names(logs: Sequence[Path]) -> list[str]:
    """The output folder name of each log, in order: the file name without its extension
    (``dive07.bag`` -> ``dive07``). Logs sharing one are told apart by as many parent folders
    as it takes (``day1/dive.bag``, ``day2/dive.bag`` -> ``day1_dive``, ``day2_dive``); what
    is still alike (``a/dive.bag``, ``a/dive.mcap``) gets ``-2``, ``-3`` in the order given."""
    paths = [Path(p) for p in logs]
    names = [_stem(p) for p in paths]
    for stem in {n for n in names if names.count(n) > 1}:
        group = [i for i, n in enumerate(names) if n == stem]
        parents = {i: [p for p in paths[i].parent.parts if p != paths[i].anchor] for i in group}
        for depth in range(1, max(len(v) for v in parents.values()) + 1):
            tried = {i: "_".join([*parents[i][-depth:], stem]) for i in group}
            if len(set(tried.values())) == len(group):
                names = [tried.get(i, n) for i, n in enumerate(names)]
                break
    taken = {MANIFEST_FILE, LOCK_FILE}  # the campaign's own files
    unique = []
    for name in names:
        candidate, k = name, 1
        while candidate in taken:
            k += 1
            candidate = f"{name}-{k}"
        taken.add(candidate)
        unique.append(candidate)
    return unique


def _check_arguments(
    logs: Sequence[str | Path],
    out: Path,
    scheduler: str | None,
    workers: int | None,
    threads_per_task: int,
) -> list[Path]:
    """The logs as absolute paths (the workers may run elsewhere on a shared filesystem)."""
    if isinstance(logs, str | Path) or not logs:
        raise CampaignError("DIVE: no dive log given; name one or more logs (.bag or ROS 2 bags)")
    seen: set[Path] = set()
    paths: list[Path] = []
    for log in logs:
        p = Path(log).expanduser().resolve()
        if not p.exists():
            raise CampaignError(f"DIVE: {log}: no such file or directory; check the path")
        if p in seen:
            raise CampaignError(f"DIVE: {log} is given twice; name each log once")
        seen.add(p)
        paths.append(p)
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out: {out} is a file; give a folder (it is created if missing)")
    if isinstance(threads_per_task, bool) or not isinstance(threads_per_task, int):
        raise CampaignError(
            f"--threads-per-task: expected an integer >= 1, got {threads_per_task!r}"
        )
    if threads_per_task < 1:
        raise CampaignError(f"--threads-per-task: expected an integer >= 1, got {threads_per_task}")
    if workers is not None:
        if scheduler is not None:
            raise CampaignError(
                "--workers: sets the size of the local cluster only; the cluster at "
                "--scheduler has its own workers (leave one of the two out)"
            )
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise CampaignError(f"--workers: expected an integer >= 1, got {workers!r}")
    if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
        raise CampaignError(
            f"--scheduler: expected an address such as tcp://host:8786, got {scheduler!r}"
        )
    return paths


def _check_folders(jobs: list[_Job], manifest: Manifest) -> None:
    """A dive folder is only ever replaced when this campaign wrote it (the manifest names
    it): ``--out`` may be a folder that holds other things."""
    for job in jobs:
        if job.out_dir.exists() and job.name not in manifest.dives:
            raise CampaignError(
                f"--out: {job.out_dir} exists but {manifest.path} does not list it, so mapper "
                f"batch did not write it; move it away or choose another --out"
            )


# One dive at a time per worker process, even on a worker started with several threads: a
# reconstruction assumes the process (its pyplot figures, its worker pools) is its own.
_ONE_DIVE = threading.Lock()


def _finite(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else repr(e)}"


def reconstruct_dive(
    log: Path,
    out_dir: Path,
    rig: Rig | None,
    config: PipelineConfig | None,
    processes: int,
    write_frame_clouds: bool,
    code: str | None = None,
) -> dict:
    """The task: reconstruct one dive into a fresh ``out_dir`` on ``processes`` cores, on a
    worker whose :func:`code_version` is ``code`` (None: any). Never raises: returns the
    outcome's fields, a failure as its one-line error."""
    t0 = time.perf_counter()
    cpu0 = _process_cpu_s()
    with _ONE_DIVE:
        try:
            # The manifest records the client's code version as the one that made the dive.
            if code is not None and code_version() != code:
                raise CampaignError(
                    f"this worker runs mapper {code_version()}, the client {code}; install "
                    "the same version of the project on every worker"
                )
            if processes > 1 and multiprocessing.current_process().daemon:
                raise CampaignError(
                    f"this Dask worker is a daemonic process, which cannot start the {processes} "
                    "processes --threads-per-task asks for; start the workers with "
                    "DASK_DISTRIBUTED__WORKER__DAEMON=False, or use --threads-per-task 1"
                )
            from mapper.reconstruct import reconstruct

            # a folder left by an earlier run of this dive: stale frames must not survive
            if out_dir.exists():
                shutil.rmtree(out_dir)
            result = reconstruct(
                log,
                out_dir,
                rig=rig,
                config=config,
                progress=False,
                write_frame_clouds=write_frame_clouds,
                processes=processes,
            )
        except Exception as e:  # every failure is this dive's outcome, never the campaign's
            return {"status": "failed", "error": _one_line(e), "wall_s": time.perf_counter() - t0}
    return {
        "status": "done",
        "error": None,
        "frames": int(result.frames),
        "points": int(result.points),
        "mae_cm": _finite(result.metrics.get("mae_cm")),
        "ate_m": _finite(result.metrics.get("ate_rmse_m")),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": _process_cpu_s() - cpu0,
    }


def _process_cpu_s() -> float:
    """CPU time (s) of this process and of its finished children: a task's own cost."""
    import resource

    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _outcome(job: _Job, fields: dict) -> DiveOutcome:
    return DiveOutcome(
        name=job.name,
        log=job.log,
        out_dir=job.out_dir,
        status=fields["status"],
        error=fields.get("error"),
        frames=int(fields.get("frames") or 0),
        points=int(fields.get("points") or 0),
        mae_cm=fields.get("mae_cm"),
        ate_m=fields.get("ate_m"),
        wall_s=float(fields.get("wall_s") or 0.0),
        cpu_s=float(fields.get("cpu_s") or 0.0),
    )


def _entry(job: _Job, outcome: DiveOutcome) -> dict:
    return {
        "log": str(job.log),
        "fingerprint": job.fingerprint.to_dict(),
        "status": outcome.status,
        "error": outcome.error,
        "frames": outcome.frames,
        "points": outcome.points,
        "mae_cm": outcome.mae_cm,
        "ate_m": outcome.ate_m,
        "wall_s": round(outcome.wall_s, 3),
        "finished": None
        if outcome.status == "pending"
        else datetime.now(UTC).isoformat(timespec="seconds"),
    }


def _task_fields(future) -> dict:
    """The task's outcome, or the failure of the task itself (its worker died, it was
    cancelled, its result could not be sent back) as a failed dive."""
    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker:
        error = (
            "KilledWorker: every worker that ran this dive died (out of memory, or a crash in "
            "a native library); the workers' logs say why"
        )
    except BaseException as e:  # a cancelled future raises a BaseException
        if isinstance(e, KeyboardInterrupt | SystemExit):
            raise
        error = _one_line(e)
    return {"status": "failed", "error": error}


def _cores() -> int:
    """The cores this process may run on (a container's share, not the host's)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _pin(cores: set[int]) -> list[int]:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, cores)
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []


def _pin_workers(client, threads_per_task: int) -> None:
    """Give each local worker process its own ``threads_per_task`` cores (CPU affinity).

    Why: a dive on "one core" still runs a log-reading thread, the map's carving threads
    and native libraries' pools beside its main loop (about 1.2 cores when it has the
    machine to itself), so unpinned workers oversubscribe the machine, and a campaign on
    two workers ran no faster than on one. Pinned, a task uses exactly its share. Workers
    beyond the cores share them round-robin; where affinity is not available nothing is
    pinned."""
    if not hasattr(os, "sched_getaffinity"):
        return
    cores = sorted(os.sched_getaffinity(0))
    for k, address in enumerate(sorted(client.scheduler_info()["workers"])):
        own = {cores[(k * threads_per_task + c) % len(cores)] for c in range(threads_per_task)}
        client.run(_pin, own, workers=[address])


@contextlib.contextmanager
def connect(
    scheduler: str | None, workers: int | None = None, threads_per_task: int = 1
) -> Iterator[tuple[object, str]]:
    """A ``distributed.Client`` and its scheduler's address: to the cluster at ``scheduler``
    (left running), or to a ``LocalCluster`` on 127.0.0.1 of ``workers`` single-threaded
    worker processes (default: as many as there are cores for tasks of
    ``threads_per_task`` cores), shut down afterwards."""
    import dask
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError, TypeError) as e:
            raise CampaignError(
                f"--scheduler: no Dask scheduler answered at {scheduler} within "
                f"{CONNECT_TIMEOUT_S:g} s ({_one_line(e)}); start one with `dask scheduler` "
                "(see README, Survey campaigns), or leave --scheduler out to use this machine"
            ) from None
        try:
            yield client, scheduler
        finally:
            client.close()
        return
    settings = {
        # A task on more than one core starts child processes (fusion, the rebuild), which
        # a daemonic process may not have. The workers still end with the cluster: it is
        # closed on the way out, whatever happens. (The nanny reads it at each restart.)
        "distributed.worker.daemon": False,
        # A dive whose worker dies is tried once more (another dive beside it may have
        # taken the memory), not three times, each on a freshly started worker.
        "distributed.scheduler.allowed-failures": 1,
    }
    with dask.config.set(settings):
        cluster = LocalCluster(
            n_workers=workers or max(1, _cores() // threads_per_task),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            # A task is a whole dive that Dask cannot spill: a per-worker share of the RAM
            # would terminate a large dive instead of letting it use what is free.
            memory_limit=0,
            silence_logs=logging.ERROR,
        )
        try:
            client = Client(cluster)
            try:
                _pin_workers(client, threads_per_task)
                yield client, cluster.scheduler_address
            finally:
                client.close()
        finally:
            cluster.close()


def run_batch(
    logs: Sequence[str | Path],
    out_dir: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    config_path: str | Path | None = None,
    rig_path: str | Path | None = None,
    progress: bool = True,
    threads_per_task: int = 1,
    force: bool = False,
    write_frame_clouds: bool = True,
) -> BatchSummary:
    """Reconstruct every log in ``logs`` into ``out_dir/<name>/`` (see :func:`dive_names`),
    one Dask task per dive on ``threads_per_task`` cores, and keep ``out_dir/manifest.json``.

    ``scheduler``: the address of an existing cluster (``tcp://host:8786``); by default a
    ``LocalCluster`` on 127.0.0.1 of ``workers`` processes (default: the cores divided by
    ``threads_per_task``), shut down at the end. A dive
    whose log, config, rig, code version and options are unchanged and whose outputs are
    still there is skipped, unless ``force``. ``config_path`` and ``rig_path`` are read here
    and sent to the workers. A failing dive is an outcome, never an exception; bad arguments
    raise :class:`~mapper.campaign.CampaignError` before any work."""
    t0 = time.perf_counter()
    out = Path(out_dir).expanduser().resolve()
    paths = _check_arguments(logs, out, scheduler, workers, threads_per_task)
    config = rig = None
    # read here, so that a bad file stops the campaign before any work (the pipeline's
    # modules take seconds to load: only when there is a file to read)
    if config_path is not None:
        from mapper.pipeline import PipelineConfig

        config = PipelineConfig.from_toml(config_path)
    if rig_path is not None:
        from mapper.rig import load_rig

        rig = load_rig(rig_path)
    out.mkdir(parents=True, exist_ok=True)
    jobs = [_Job(n, p, out / n) for n, p in zip(dive_names(paths), paths, strict=True)]
    settings = (settings_digest(config_path), settings_digest(rig_path), code_version())
    task = functools.partial(
        reconstruct_dive,
        rig=rig,
        config=config,
        processes=threads_per_task,
        write_frame_clouds=bool(write_frame_clouds),
        code=settings[2],
    )
    outcomes: dict[str, DiveOutcome] = {}
    with (
        Manifest.locked(out) as manifest,
        contextlib.ExitStack() as stack,
    ):
        _check_folders(jobs, manifest)
        bar = stack.enter_context(
            tqdm(total=len(jobs), unit="dive", desc="batch", disable=not progress)
        )
        bar.set_postfix(failed=0, refresh=False)
        client = address = None
        futures = {}
        # Largest logs first, hashed and submitted one by one: the cluster starts working
        # on the first stale dive while the others are hashed, and a long dive never
        # starts last.
        for job in sorted(jobs, key=lambda j: -_size(j.log)):
            job.fingerprint = Fingerprint(_log_digest(job.log), *settings, bool(write_frame_clouds))
            if not force and manifest.is_current(job.name, job.fingerprint, job.out_dir):
                recorded = {**manifest.dives[job.name], "status": "skipped", "wall_s": 0.0}
                outcomes[job.name] = _outcome(job, recorded)
                bar.update(1)
                continue
            if client is None:
                client, address = stack.enter_context(connect(scheduler, workers, threads_per_task))
            # claimed before it runs: a campaign killed now still knows the folder is its own
            manifest.record(job.name, _entry(job, _outcome(job, {"status": "pending"})))
            manifest.save()
            key = f"reconstruct-{job.name}-{uuid.uuid4().hex[:8]}"
            futures[client.submit(task, job.log, job.out_dir, key=key, pure=False)] = job
        if futures:
            from distributed import as_completed

            n_failed = 0
            for future in as_completed(futures):
                job = futures[future]
                outcome = outcomes[job.name] = _outcome(job, _task_fields(future))
                manifest.record(job.name, _entry(job, outcome))
                manifest.save()
                n_failed += outcome.status == "failed"
                bar.set_postfix(failed=n_failed, refresh=False)
                bar.update(1)
        bar.close()  # before a local cluster's shutdown, which takes seconds
        n_workers = len(client.nthreads()) if client is not None else 0
    return BatchSummary(
        dives=[outcomes[j.name] for j in jobs],
        wall_s=time.perf_counter() - t0,
        workers=n_workers,
        scheduler=address or "",
    )


def _log_digest(path: Path) -> str:
    try:
        return sha256_of(path)
    except OSError as e:
        raise CampaignError(
            f"DIVE: {path}: cannot read ({e.strerror or e}); check its permissions"
        ) from None


def _size(path: Path) -> int:
    if path.is_dir():
        return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
    return path.stat().st_size


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" if n == 1 else f"{n} {noun}s"


def _cell(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def summary_table(summary: BatchSummary) -> str:
    """The campaign as a pilot reads it: one row per dive, the failures' errors, a total."""
    header = ("dive", "status", "frames", "points", "MAE cm", "ATE m", "wall s")
    rows = [
        (
            d.name,
            d.status,
            str(d.frames) if d.status != "failed" else "-",
            str(d.points) if d.status != "failed" else "-",
            _cell(d.mae_cm, 2),
            _cell(d.ate_m, 3),
            f"{d.wall_s:.1f}",
        )
        for d in summary.dives
    ]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]

    def line(r: tuple[str, ...]) -> str:
        cells = [r[0].ljust(widths[0]), r[1].ljust(widths[1])]
        cells += [c.rjust(w) for c, w in zip(r[2:], widths[2:], strict=True)]
        return "  ".join(cells).rstrip()

    lines = [line(header), *(line(r) for r in rows)]
    lines += [f"failed: {d.name}: {d.error}" for d in summary.failed]
    count = {s: sum(d.status == s for d in summary.dives) for s in ("done", "skipped", "failed")}
    where = (
        f" on {_plural(summary.workers, 'worker')} ({summary.scheduler})"
        if summary.scheduler
        else " (nothing to reconstruct)"
    )
    lines.append(
        f"{_plural(len(summary.dives), 'dive')}: {count['done']} done, {count['skipped']} "
        f"skipped, {count['failed']} failed in {summary.wall_s:.1f} s{where}"
    )
    return "\n".join(lines)
