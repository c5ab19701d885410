"""The ``hmd`` command line. Each subcommand lives in its own module of this package.

A module ``hmdlib.cli.<name>`` registers itself by defining ``add_parser(subparsers)``, which adds a
sub-parser and sets ``func`` (taking the parsed ``argparse.Namespace``, returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from hmdlib.errors import HmdError

SUBCOMMAND_MODULES = ("data", "train", "evaluate", "sweep", "study", "figures", "course", "stream")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="hmd", description="hmdlib: full-body poses from a head-mounted device"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(f"hmdlib.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"hmdlib.cli.{name}":
                continue  # subcommand not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except HmdError as exc:
        print(f"hmd {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
