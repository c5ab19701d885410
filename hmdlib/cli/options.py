"""Argument blocks that several ``hmd`` subcommands share, written once (not a subcommand itself)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subcommand(subparsers, name: str, help: str, doc: str | None) -> argparse.ArgumentParser:
    """The sub-parser ``hmd <name>``, whose ``--help`` shows the module docstring ``doc`` as written."""
    return subparsers.add_parser(
        name, help=help, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def add_set_option(parser: argparse.ArgumentParser, what: str = "a config field") -> None:
    """``--set KEY=VALUE`` (repeatable) into ``args.overrides``: RunConfig fields in TOML value syntax."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"override {what} (TOML value syntax); repeatable",
    )


def add_cache_dir_option(parser: argparse.ArgumentParser) -> None:
    """``--cache-dir``: the prepared-data cache (``None``: ``$HMD_CACHE_DIR`` or ``~/.cache/hmdlib``)."""
    parser.add_argument(
        "--cache-dir", type=Path, default=None, help="data cache (default: $HMD_CACHE_DIR or ~/.cache/hmdlib)"
    )


def add_start_frame_option(
    parser: argparse.ArgumentParser, default: int | None = 0, default_text: str = "0"
) -> None:
    """``--start-frame``: the first frames of each test window that the metrics leave out."""
    parser.add_argument(
        "--start-frame",
        type=int,
        default=default,
        help=f"leave the first frames of each test window out (default {default_text})",
    )


def path_name(text: str) -> str:
    """``type=`` of an option whose value becomes a file or folder name (``hmd evaluate --label``): one path
    component (:func:`hmdlib.training.config.check_path_name`: no separator, no ``..``, not empty), so the
    output lands in the folder meant; anything else is a usage error naming the option."""
    from hmdlib.errors import ConfigError
    from hmdlib.training.config import check_path_name

    try:
        return check_path_name(text, "name")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
