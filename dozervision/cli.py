"""Command-line entry point: ``dozervision COMMAND ...`` (a thin shell over the pipeline modules)."""

from __future__ import annotations

import argparse
import sys

from dozervision.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dozervision", description=__doc__)
    parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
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
