"""``mapper simulate``: simulate an inspection dive and write it as a ROS 1 dive log."""

from __future__ import annotations

import argparse

SCENES = ("piling", "bop", "pier", "mooring")


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "simulate",
        help="simulate an orthogonal-sonar inspection dive and write a ROS 1 bag",
        description=(
            "Simulate one of the built-in dives (the tank piling at 20 deg grazing, the "
            "blowout-preventer mock-up at several depths, or the pier-piling field) with both "
            "sonars, IMU, DVL, pressure and ground truth, and write a ROS 1 bag with the "
            "messages a BlueROV2 + Oculus vehicle records. The scene and dive settings are "
            "recorded in the log as JSON."
        ),
    )
    p.add_argument("--scene", choices=SCENES, default="pier", help="built-in dive (default pier)")
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="SECONDS",
        help="dive length in s (default: the dive's own, 120 / 180 / 360 s)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--out",
        required=True,
        metavar="FILE.bag",
        help="output ROS 1 bag (with --campaign: the folder the campaign's logs go into)",
    )
    p.add_argument(
        "--campaign",
        type=int,
        default=None,
        metavar="N",
        help=(
            "simulate a survey campaign of N dives of one site (pier or mooring): each starts "
            "elsewhere on the site's loop, in either direction, for half to all of --duration "
            "(default 120 s), and gets a site fix beside its log (DIVE.site.json: the true start "
            "plus --fix-sigma noise); campaign.json holds the true start poses"
        ),
    )
    p.add_argument(
        "--fix-sigma",
        type=float,
        nargs=2,
        default=(1.0, 2.0),
        metavar=("XY_M", "YAW_DEG"),
        help="with --campaign: 1-sigma error of each dive's start fix (default 1.0 m, 2.0 deg)",
    )
    p.add_argument("--rig", default=None, help="rig TOML (default: built-in BlueROV2 Heavy)")
    p.add_argument(
        "--pitch", type=float, default=None, metavar="DEG", help="override the sonar pitch (deg)"
    )
    p.add_argument("--walls", action="store_true", help="add tank walls / a quay wall")
    p.add_argument("--no-floor", action="store_true", help="leave out the floor / seabed")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes rendering pings (default: min(2, CPUs)); the log is the same for any",
    )
    p.add_argument(
        "--ping-format",
        choices=("jpeg", "png"),
        default="jpeg",
        help="how pings are recorded: jpeg (default; quality 80, as the public Oculus driver "
        "records them, artefacts included) or png (lossless)",
    )
    p.add_argument("--force", action="store_true", help="overwrite FILE.bag if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import os
    import time
    from pathlib import Path

    from mapper.rig import load_rig
    from mapper.sim.dive import simulate_dive
    from mapper.sim.record import write_dive

    if args.campaign is not None:
        return _run_campaign(args)
    if args.duration is not None and not args.duration > 0:
        from mapper.sim.sonar_model import SimError

        raise SimError(f"--duration: must be a positive number of seconds (got {args.duration})")
    out = Path(args.out)
    if out.suffix != ".bag":
        from mapper.sim.sonar_model import SimError

        raise SimError(f"--out: a ROS 1 bag must end in .bag (got {out})")
    if out.exists() and not args.force:
        from mapper.sim.sonar_model import SimError

        raise SimError(f"--out: {out} exists already; pass --force to overwrite it")
    overrides: dict = {"seed": args.seed, "walls": args.walls, "floor": not args.no_floor}
    if args.duration is not None:
        overrides["duration_s"] = args.duration
    if args.pitch is not None:
        overrides["pitch_deg"] = args.pitch
    rig = load_rig(args.rig)
    t0 = time.perf_counter()
    dive = simulate_dive(args.scene, rig, **overrides)
    workers = args.workers if args.workers is not None else min(2, os.cpu_count() or 1)
    if workers < 1:
        from mapper.sim.sonar_model import SimError

        raise SimError(f"--workers: must be >= 1 (got {workers})")
    counts = write_dive(
        dive,
        out,
        overwrite=args.force,
        progress=not args.quiet,
        workers=workers,
        ping_format=args.ping_format,
    )
    if not args.quiet:
        n = sum(counts.values())
        size = out.stat().st_size / 1e6
        print(
            f"wrote {out} ({size:.1f} MB): {dive.n_frames} sonar pairs, {n} messages, "
            f"{dive.spec.duration_s:g} s dive, in {time.perf_counter() - t0:.1f} s"
        )
    return 0


def _run_campaign(args: argparse.Namespace) -> int:
    import os
    import time

    from mapper.rig import load_rig
    from mapper.sim.campaign import plan_campaign, write_campaign
    from mapper.sim.sonar_model import SimError

    if args.pitch is not None or args.walls or args.no_floor:
        raise SimError("--campaign: --pitch, --walls and --no-floor apply to a single dive only")
    sigma_xy, sigma_yaw = args.fix_sigma
    plan = plan_campaign(
        args.campaign,
        args.scene,
        120.0 if args.duration is None else args.duration,
        args.seed,
        sigma_xy,
        sigma_yaw,
    )
    workers = args.workers if args.workers is not None else min(2, os.cpu_count() or 1)
    if workers < 1:
        raise SimError(f"--workers: must be >= 1 (got {workers})")
    t0 = time.perf_counter()
    record = write_campaign(
        plan,
        args.out,
        sigma_xy,
        sigma_yaw,
        rig=load_rig(args.rig),
        overwrite=args.force,
        progress=not args.quiet,
        workers=workers,
        ping_format=args.ping_format,
    )
    if not args.quiet:
        total = sum(d["spec"]["duration_s"] for d in record["dives"])
        print(
            f"wrote {len(plan)} dives ({total:g} s of diving) with their site fixes into "
            f"{args.out} in {time.perf_counter() - t0:.1f} s; true starts in campaign.json"
        )
    return 0
