"""``mapper demo``: the whole system on a built-in simulated dive, in one command."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "demo",
        help="simulate the built-in pier-field dive and reconstruct it (the README's main job)",
        description="Simulate a dive (default: the pier-pilings field at 10 m range, as in the "
        "paper's field experiment), write it as a ROS 1 bag, reconstruct it with fusion, the "
        "pose graph and the voxel map, and write a report with figures. With --serve, keep the "
        "gRPC server running on the result.",
    )
    p.add_argument("--scene", choices=("pier", "piling", "bop", "mooring"), default="pier")
    p.add_argument(
        "--duration", type=float, default=60.0, metavar="SECONDS", help="dive length (default 60 s)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument(
        "--serve", action="store_true", help="serve the resulting map over gRPC afterwards"
    )
    p.add_argument("--address", default="127.0.0.1:50051", help="with --serve: host:port")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import os
    from pathlib import Path

    from mapper.commands.reconstruct import print_summary
    from mapper.reconstruct import MAP_FILE, reconstruct
    from mapper.sim.dive import simulate_dive
    from mapper.sim.record import write_dive
    from mapper.sim.sonar_model import SimError

    if not args.duration > 0:
        raise SimError(f"--duration: must be a positive number of seconds (got {args.duration})")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    # named by its ping format too: a log simulated before pings were JPEG is not reused
    ping_format = "jpeg"
    bag = out / f"{args.scene}_{args.duration:g}s_seed{args.seed}_{ping_format}.bag"
    if not bag.exists():
        print(f"simulating a {args.duration:g} s {args.scene} dive -> {bag}")
        dive = simulate_dive(args.scene, duration_s=args.duration, seed=args.seed)
        partial = bag.with_suffix(".partial.bag")
        write_dive(
            dive,
            partial,
            overwrite=True,
            progress=not args.quiet,
            workers=min(2, os.cpu_count() or 1),
            ping_format=ping_format,
        )
        partial.replace(bag)  # a half-written log is never mistaken for a finished one
    else:
        print(f"using the simulated dive {bag}")
    print(f"reconstructing -> {out}/")
    result = reconstruct(bag, out, progress=not args.quiet)
    print_summary(result)
    if args.serve:
        from mapper.cli import main as cli_main
        from mapper.eval.trajectory import read_tum

        x, y, z = read_tum(out / "trajectory.tum")[1][-1][:3, 3]
        print(f"serving {out / MAP_FILE} on {args.address}; try, in another terminal:")
        print(f"  mapper query --server {args.address} distance {x:.2f} {y:.2f} {z:.2f}")
        print(f"  mapper query --server {args.address} stats")
        return cli_main(["serve", "--address", args.address, "--map", str(out / MAP_FILE)])
    return 0
