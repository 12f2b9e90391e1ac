"""``mapper rig``: check a rig file and print what it describes."""

from __future__ import annotations

import argparse
import math


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("rig", help="validate a rig file and print its sensors")
    p.add_argument(
        "rig", nargs="?", default=None, help="rig TOML (default: built-in BlueROV2 Heavy)"
    )
    p.set_defaults(func=run)
    return p


def _device(dev) -> str:
    """One line on how a live session reaches a sensor."""
    if dev is None:
        return "device: none (logs only; add a [.device] table for live sessions)"
    where = {
        "oculus": "found by its part number" if dev.address == "auto" else f"at {dev.address}",
        "a50": f"at {dev.address}",
        "rti": f"on {dev.port} at {dev.baud} baud" if dev.port else f"at {dev.address}",
        "vn100": f"on {dev.port} at {dev.baud} baud",
        "mavlink": f"over {dev.url}",
    }[dev.kind]
    latency = f", latency {dev.latency_s * 1e3:g} ms" if dev.latency_s else ""
    return f"device: {dev.kind} {where}{latency}"


def run(args: argparse.Namespace) -> int:
    from mapper.rig import load_rig

    rig = load_rig(args.rig)
    print(
        f"rig {rig.name} ({rig.source}), preset {rig.preset}, pitch {math.degrees(rig.pitch_rad):.1f} deg"
    )
    for which, s in (("horizontal", rig.horizontal), ("vertical", rig.vertical)):
        print(
            f"  {which:10s} {s.model}: {s.n_beams} beams x {s.n_ranges} bins, "
            f"{math.degrees(s.horizontal_aperture_rad):.0f} x {math.degrees(s.vertical_aperture_rad):.0f} deg, "
            f"{s.range_m:g} m at {s.range_resolution_m * 100:g} cm, topic {s.topic}"
        )
        print(f"             {_device(s.device)}")
    print(
        f"  dvl        {rig.dvl.model}: {rig.dvl.rate_hz:g} Hz, sigma {rig.dvl.velocity_sigma_mps * 100:g} cm/s"
    )
    print(f"             {_device(rig.dvl.device)}")
    print(f"  imu        {rig.imu.model}: {rig.imu.rate_hz:g} Hz")
    print(f"             {_device(rig.imu.device)}")
    print(
        f"  pressure   {rig.pressure.model}: {rig.pressure.rate_hz:g} Hz, {rig.pressure.water} water"
    )
    print(f"             {_device(rig.pressure.device)}")
    return 0
