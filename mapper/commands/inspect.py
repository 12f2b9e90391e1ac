"""``mapper inspect``: what a dive log holds -- topics, types, counts, rates, duration."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "inspect",
        help="list a dive log's topics, message types, counts, rates and duration",
        description=(
            "Print a table of the topics in a dive log (ROS 1 .bag, or a ROS 2 bag "
            "directory / .db3 / .mcap): message type, role, count, mean rate and time span. "
            "With --check, also decode every sonar pair and navigation message."
        ),
    )
    p.add_argument(
        "log", nargs="+", help="dive log: a ROS 1 .bag (or several split ones) or a ROS 2 bag"
    )
    p.add_argument("--rig", default=None, help="rig TOML (default: built-in BlueROV2 Heavy)")
    p.add_argument("--horizontal-topic", default=None, help="horizontal sonar topic")
    p.add_argument("--vertical-topic", default=None, help="vertical sonar topic")
    p.add_argument(
        "--check",
        action="store_true",
        help="decode every ping pair and nav message and report pairs, DVL dropouts, scene",
    )
    p.add_argument("--slop", type=float, default=None, help="pairing slop in s (default: rig)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from tqdm import tqdm

    from mapper.logs import DiveLog, Topics
    from mapper.logs.preflight import navigation_problems
    from mapper.measurements import DvlSample
    from mapper.rig import load_rig
    from mapper.sim.scene_record import scene_record

    rig = load_rig(args.rig)
    topics = Topics.from_rig(rig)
    if args.horizontal_topic:
        topics = dataclasses.replace(topics, horizontal=args.horizontal_topic)
    if args.vertical_topic:
        topics = dataclasses.replace(topics, vertical=args.vertical_topic)
    path = args.log[0] if len(args.log) == 1 else args.log
    with DiveLog.open(path, rig, topics) as log:
        print(log.summary().table())
        for problem in navigation_problems(log):
            print(f"cannot reconstruct: {problem}")
        if not args.check:
            return 0
        n_pairs = 0
        shapes = set()
        for pair in tqdm(
            log.pairs(args.slop),
            total=log.n_pairs_estimate,
            desc="pairs",
            unit="pair",
            leave=False,
            disable=None,  # no bar when stderr is not a terminal: errors stay one line
        ):
            n_pairs += 1
            shapes.add((pair.horizontal.shape, pair.vertical.shape))
        n_nav = n_dvl = n_lost = 0
        nav = log.nav()
        dropped = dict(log.dropped)
        for s in nav:
            n_nav += 1
            if isinstance(s, DvlSample):
                n_dvl += 1
                n_lost += not s.valid
        gt = log.ground_truth()
        scene = scene_record(log)
        print(f"check: {n_pairs} sonar pairs decoded, shapes {sorted(shapes)}")
        print(f"check: {n_nav} nav samples; DVL {n_dvl}, of which {n_lost} without bottom lock")
        print(f"check: {len(gt)} ground-truth poses; scene: {_scene_name(scene)}")
        for what, n in sorted(dropped.items()):
            print(f"check: dropped {n} nav samples ({what})")
    return 0


def _scene_name(scene: dict | None) -> str:
    if scene is None:
        return "none"
    for key in ("name", "scene", "kind", "type"):
        if isinstance(scene.get(key), str):
            return f"{scene[key]} ({len(scene)} keys)"
    return f"recorded ({len(scene)} keys)"
