"""Command-line entry point: ``dozervision COMMAND ...``, a thin shell over the pipeline.

The one rule for errors and Ctrl-C is here (docs/errors.md):

* a user mistake (:class:`~dozervision.errors.UserError`, a wrong option included) is one line
  on stderr, ``dozervision: error: ...`` or ``dozervision COMMAND: error: ...``, exit 2;
* a file the system refused (a full disk, a read-only file system, no permission) that no
  command turned into a message of its own is one line naming the file, exit 2;
* Ctrl-C ends the live commands (:data:`LIVE_COMMANDS`: ``track``, ``sim-pc1``) normally: they
  print their summary and exit 0. Any other command (and a live one run from inside another,
  as ``demo`` runs ``track``) stops: ``dozervision: interrupted``, exit 130, and nothing it
  was writing is left half-written (every output is committed by a rename, the temporaries
  are removed as the interrupt unwinds).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import NoReturn

from dozervision import __version__
from dozervision.errors import UserError, os_reason

# modules of dozervision.commands; each registers its subcommands with add_parsers(sub)
COMMANDS = ("calibrate", "demo", "track", "sim_pc1", "diff", "calibrate_laser", "reprocess",
            "aux", "stripe", "scan", "view")
#: the module registering each subcommand: a run of one command imports only its module (the
#: others' imports, the tracker's and the serial link's, cost about 0.2 s of start-up)
COMMAND_MODULES = {"calibrate": "calibrate", "calibrate-floor": "calibrate", "demo": "demo",
                   "track": "track", "sim-pc1": "sim_pc1", "diff": "diff",
                   "calibrate-laser": "calibrate_laser", "reprocess": "reprocess",
                   "aux": "aux", "stripe": "stripe", "scan": "scan", "view": "view"}
#: commands for which Ctrl-C is the normal end of a run (when the user ran them directly);
#: their ``args.ctrl_c_ends_run`` says so
LIVE_COMMANDS = frozenset({"track", "sim-pc1"})
INTERRUPTED = 130  # the shell's code for a process ended by SIGINT (128 + 2)

_depth = 0  # main() calls in progress: the demo runs commands through main() too


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are one line naming the command, with where to read more,
    instead of the usage block: ``dozervision track: error: ... (dozervision track --help for
    more)``; exit code 2."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {text} ({self.prog} --help for more)\n")


def build_parser(modules: tuple[str, ...] = COMMANDS) -> argparse.ArgumentParser:
    """The parser of the subcommands of ``modules`` (default: all of them)."""
    parser = OneLineParser(prog="dozervision", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"dozervision {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=OneLineParser)
    for name in modules:
        importlib.import_module(f"dozervision.commands.{name}").add_parsers(sub)
    return parser


def _os_error_line(exc: OSError) -> str | None:
    """One line for an OSError that names a file; None for any other (a programming error)."""
    if exc.filename is None:
        return None
    return f"{exc.filename}: {os_reason(exc)}"


def main(argv: list[str] | None = None) -> int:
    """Run one command; returns its exit code (0, 1 a run without result, 2 a user mistake,
    130 interrupted)."""
    global _depth
    argv = sys.argv[1:] if argv is None else list(argv)
    from dozervision.native import separate_python_stderr

    restore = separate_python_stderr() if _depth == 0 else (lambda: None)
    _depth += 1
    try:
        return _run(argv, top=_depth == 1)
    finally:
        _depth -= 1
        restore()


def _run(argv: list[str], top: bool) -> int:
    # a command named first needs only its own module; anything else (no command, --help,
    # --version, a misspelt command) gets the full parser and its messages
    module = COMMAND_MODULES.get(argv[0]) if argv else None
    try:
        parser = build_parser((module,) if module else COMMANDS)
        args, extra = parser.parse_known_args(argv)
        if extra:  # said by the command's parser, so that the message names the command
            _command_parser(parser, args.command).error(
                f"unrecognized arguments: {' '.join(extra)}")
    except KeyboardInterrupt:
        return _interrupted()
    args.ctrl_c_ends_run = top and args.command in LIVE_COMMANDS
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"dozervision: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        return _interrupted()
    except OSError as exc:
        line = _os_error_line(exc)
        if line is None:
            raise
        print(f"dozervision: error: {line}", file=sys.stderr)
        return UserError.exit_code


def _command_parser(parser: argparse.ArgumentParser, command: str) -> argparse.ArgumentParser:
    """The sub-parser of ``command`` (the top-level parser if there is none)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action.choices.get(command, parser)
    return parser


def _interrupted() -> int:
    print("dozervision: interrupted", file=sys.stderr)
    return INTERRUPTED
