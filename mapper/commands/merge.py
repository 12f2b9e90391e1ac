"""``mapper merge``: dives of one site merged into one site map, mesh and report."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "merge",
        help="merge reconstructed dives of one site into one site map",
        description="Merge the dives in DIR (folders of `mapper batch`, or of `mapper "
        "reconstruct`) into one map of the site. Each dive's start fix (site_prior.json in its "
        "folder, or DIVE.site.json beside its log) places it; dives that looked at the same "
        "place are registered to each other and joined in one robust pose graph; every frame "
        "is then integrated again at its site pose. Writes --out/site.vmap, mesh.ply, "
        "trajectories/, clouds/, site.json and report.md with site.png.",
    )
    p.add_argument("dirs", nargs="+", metavar="DIR", help="campaign or dive folders")
    p.add_argument("--out", required=True, metavar="SITE", help="site folder (created if missing)")
    p.add_argument(
        "--processes", type=int, default=None, help="processes carving the frames (default 2)"
    )
    p.add_argument("--force", action="store_true", help="replace a site map already in SITE")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from mapper.campaign.merge import merge_dives

    if args.processes is not None and args.processes < 1:
        from mapper.campaign import CampaignError

        raise CampaignError(f"--processes: expected an integer >= 1, got {args.processes}")
    result = merge_dives(
        args.dirs, args.out, processes=args.processes, progress=not args.quiet, force=args.force
    )
    used = sum(m.accepted for m in result.matches)
    pairs = sum(p.accepted for p in result.pairs)
    print(
        f"merged {len(result.dives)} dives ({result.frames} frames) into {result.out_dir}: "
        f"{pairs} of {len(result.pairs)} overlapping dive pairs aligned, {used} of "
        f"{len(result.matches)} segment registrations used, "
        f"{result.map_stats.get('occupied', 0)} occupied voxels, "
        f"{result.stage_s['total_s']:.1f} s, peak memory {result.peak_rss_mb:.0f} MB"
    )
    for p in result.pairs:
        if not p.accepted:
            print(f"  not aligned: {result.dives[p.i]} - {result.dives[p.j]}: {p.why}")
    for note in result.notes:
        print(f"  {note}")
    return 0
