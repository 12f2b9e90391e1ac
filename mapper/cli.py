"""The ``mapper`` command: one entry point, one subcommand per module in
:mod:`mapper.commands`.

A command module defines ``register(subparsers) -> argparse.ArgumentParser`` and sets
``func=run`` on its parser with ``set_defaults``; ``run(args) -> int`` returns the exit
code. Modules keep heavy imports (Open3D, GTSAM, gRPC) inside ``run`` so that ``--help``
stays instant. A :class:`~mapper.errors.MapperError` (a user mistake or a bad file) is
printed as one line on stderr with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

import mapper.commands
from mapper import __version__
from mapper.errors import MapperError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mapper",
        description=(
            "Underwater 3D occupancy mapping from two orthogonal imaging sonars, "
            "DVL, IMU and pressure. Run 'mapper demo' to see the whole system on a "
            "simulated pier-field dive."
        ),
    )
    parser.add_argument("--version", action="version", version=f"mapper {__version__}")
    sub = parser.add_subparsers(title="commands", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(mapper.commands.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        module = importlib.import_module(f"mapper.commands.{info.name}")
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except MapperError as e:
        print(f"mapper: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("mapper: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
