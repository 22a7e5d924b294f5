"""Command-line entry point: ``dozervision COMMAND ...``, a thin shell over the pipeline."""

from __future__ import annotations

import argparse
import importlib
import sys

from dozervision import __version__
from dozervision.errors import UserError

# modules of dozervision.commands; each registers its subcommands with add_parsers(sub)
COMMANDS = ("calibrate", "demo", "track", "sim_pc1", "diff", "calibrate_laser", "reprocess")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dozervision", description=__doc__)
    parser.add_argument("--version", action="version", version=f"dozervision {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"dozervision.commands.{name}").add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"dozervision: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("dozervision: interrupted", file=sys.stderr)
        return 130
