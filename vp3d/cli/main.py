"""``vp3d``: the command line.

User errors (a bad file, field or argument) print one line, ``vp3d: error: ...``, and exit with
code 2; nothing partial is written. Commands import what they need lazily so ``vp3d --help``
stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from typing import NoReturn

from vp3d import __version__
from vp3d.errors import InputError

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line (and exit code 2), like every other user error."""

    def error(self, message: str) -> NoReturn:
        raise InputError(f"{message} (see '{self.prog} --help')")


def build_parser() -> argparse.ArgumentParser:
    from vp3d.cli import (
        bench_cmd,
        navigate_cmd,
        perf_cmd,
        phantom_cmd,
        serve_sim,
        train_rl_cmd,
        train_seg_cmd,
    )

    parser = _Parser(prog="vp3d", description=(
        "VascularPilot3D in simulation: phantoms, navigation, benchmark."))
    parser.add_argument("--version", action="version", version=f"vp3d {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    bench_cmd.register(sub)
    navigate_cmd.register(sub)
    phantom_cmd.register(sub)
    serve_sim.register(sub)
    perf_cmd.register(sub)
    train_seg_cmd.register(sub)
    train_rl_cmd.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
        return int(args.run(args) or 0)
    except InputError as exc:
        print(f"vp3d: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vp3d: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
