"""Command-line entry point: ``dozervision COMMAND ...``, a thin shell over the pipeline."""

from __future__ import annotations

import argparse
import sys

from dozervision import __version__
from dozervision.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dozervision", description=__doc__)
    parser.add_argument("--version", action="version", version=f"dozervision {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    from dozervision.commands import calibrate, demo

    calibrate.add_parsers(sub)
    demo.add_parsers(sub)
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
