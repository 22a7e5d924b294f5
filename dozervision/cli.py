"""Command-line entry point: ``dozervision COMMAND ...``, a thin shell over the pipeline."""

from __future__ import annotations

import argparse
import importlib
import sys

from dozervision import __version__
from dozervision.errors import UserError

# modules of dozervision.commands; each registers its subcommands with add_parsers(sub)
COMMANDS = ("calibrate", "demo", "track", "sim_pc1", "diff", "calibrate_laser", "reprocess")
#: the module registering each subcommand: a run of one command imports only its module (the
#: others' imports, the tracker's and the serial link's, cost about 0.2 s of start-up)
COMMAND_MODULES = {"calibrate": "calibrate", "calibrate-floor": "calibrate", "demo": "demo",
                   "track": "track", "sim-pc1": "sim_pc1", "diff": "diff",
                   "calibrate-laser": "calibrate_laser", "reprocess": "reprocess"}


def build_parser(modules: tuple[str, ...] = COMMANDS) -> argparse.ArgumentParser:
    """The parser of the subcommands of ``modules`` (default: all of them)."""
    parser = argparse.ArgumentParser(prog="dozervision", description=__doc__)
    parser.add_argument("--version", action="version", version=f"dozervision {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(f"dozervision.commands.{name}").add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    # a command named first needs only its own module; anything else (no command, --help,
    # --version, a misspelt command) gets the full parser and its messages
    module = COMMAND_MODULES.get(argv[0]) if argv else None
    parser = build_parser((module,) if module else COMMANDS)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"dozervision: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("dozervision: interrupted", file=sys.stderr)
        return 130
