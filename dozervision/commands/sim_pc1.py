"""``dozervision sim-pc1``: an emulator of PC1, the real-time control computer.

For the tests, the demo, and for trying a set-up before PC1 exists. It speaks the protocol of
:mod:`dozervision.link.protocol` on a serial port (``--port``) or on a pseudo-terminal pair it
creates (``--pty [LINK]``: it prints the path of the pty's other end, which the tracker opens;
with LINK it also keeps a symlink LINK pointing at it, so that the path stays the same when the
emulator closes the pty and makes a new one for ``--close-for``).

PC1's rules (heartbeats, the stepper's answers to STEP_REQ, SCAN_CTRL and hardware-triggered
scans, the fault injection) are modelled in :mod:`dozervision.link.pc1_model`; the loop over
the port, the printing and the summary are in :mod:`dozervision.link.pc1_emulator`. At the
end (``--duration``, Ctrl-C or SIGTERM) it prints a summary, and writes it as JSON with
``--summary``. ``pose.age_ms_*`` are the POSE's own ``age_us`` (capture to sending, by PC2's
clock); ``pose.transit_ms_*`` are reception time minus ``capture_time_us``, counted only when
that difference is plausible (0-10 s), i.e. when PC2 runs on the same machine and uses the same
monotonic clock (over a pty).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dozervision.commands.argtypes import number, positive
from dozervision.errors import UserError
from dozervision.link.pc1_emulator import run_pc1_emulator
from dozervision.link.pc1_model import Pc1Options
from dozervision.link.protocol import BAUD, HEARTBEAT_HZ, LINK_LOST_S

# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


_fraction = number("a fraction 0..1", low=0, high=1)
_seconds = number("a time in s", low=0)


def add_parsers(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser(
        "sim-pc1", help="emulate PC1 (the control computer) on a serial port or a pty",
        description="PC1 emulator: heartbeats, a stepper model that acknowledges STEP_REQ, "
                    "counters of everything received, and fault injection.",
    )
    where = s.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="serial device or pyserial URL to open "
                                      "(e.g. /dev/ttyUSB1, socket://host:7000)")
    where.add_argument("--pty", nargs="?", const="", metavar="LINK",
                       help="create a pseudo-terminal pair and print the path the tracker "
                            "opens; with LINK also keep a symlink LINK to it")
    s.add_argument("--baud", type=int, default=BAUD, help="bit/s (default 115200)")
    s.add_argument("--heartbeat-hz", type=positive, default=HEARTBEAT_HZ,
                   help=f"PC1 heartbeat rate, Hz (default {HEARTBEAT_HZ:g}, the protocol's "
                        "minimum)")
    s.add_argument("--pc2-lost", type=positive, default=LINK_LOST_S, metavar="S",
                   help=f"count PC2 as lost after S seconds without its heartbeat (default "
                        f"{LINK_LOST_S:g})")
    s.add_argument("--move-time", type=_seconds, default=0.02, metavar="S",
                   help="stepper move time per STEP_REQ, s (default 0.02)")
    s.add_argument("--ack-delay", type=_seconds, default=0.0, metavar="S",
                   help="extra delay before each STEP_DONE, s")
    s.add_argument("--max-step", type=int, default=None, metavar="USTEPS",
                   help="refuse (NACK OUT_OF_RANGE) a STEP_REQ moving farther than this")
    s.add_argument("--no-trigger-line", action="store_true",
                   help="a PC1 without a camera trigger line: refuse (NACK UNSUPPORTED) "
                        "hardware-triggered scans")
    for name, what in (("drop-rx", "drop"), ("drop-tx", "drop"), ("corrupt-rx", "corrupt"),
                       ("corrupt-tx", "corrupt")):
        way = "received" if name.endswith("rx") else "sent"
        s.add_argument(f"--{name}", type=_fraction, default=0.0, metavar="F",
                       help=f"{what} this fraction of the frames {way}")
    s.add_argument("--dup-ack", type=_fraction, default=0.0, metavar="F",
                   help="send this fraction of the STEP_DONEs twice")
    s.add_argument("--slip", type=_fraction, default=0.0, metavar="F",
                   help="this fraction of the stepper's moves slips: the motor ends "
                        "--slip-usteps short while PC1 reports the target (a synthetic scan "
                        "camera shows it; the wire does not)")
    s.add_argument("--slip-usteps", type=int, default=1, metavar="USTEPS",
                   help="how far short a slipping move ends (default 1)")
    s.add_argument("--motor-state", type=Path, metavar="FILE.json",
                   help="keep the motor's true state (moves, laser, triggers) in FILE for a "
                        "synthetic scan camera in another process (simulation only)")
    s.add_argument("--close-after", type=_seconds, metavar="S",
                   help="close the port S seconds after the start (with --close-for)")
    s.add_argument("--close-for", type=_seconds, metavar="S",
                   help="keep the port closed S seconds, then open it again")
    s.add_argument("--duration", type=_seconds, metavar="S",
                   help="stop after S seconds (default: at Ctrl-C or SIGTERM)")
    s.add_argument("--seed", type=int, default=1, help="seed of the fault injection")
    s.add_argument("--log", type=Path, metavar="FILE.jsonl",
                   help="JSON-lines log of every frame received and sent")
    s.add_argument("--summary", type=Path, metavar="FILE.json",
                   help="write the end-of-run summary as JSON")
    s.add_argument("--print-rate", type=positive, default=5.0, metavar="HZ",
                   help="print at most this many received poses per second (default 5)")
    s.add_argument("--quiet", action="store_true", help="print only the summary")
    s.set_defaults(func=run_sim_pc1)


def run_sim_pc1(args: argparse.Namespace) -> int:
    if (args.close_after is None) != (args.close_for is None):
        raise UserError("--close-after and --close-for go together")
    if args.baud <= 0:
        raise UserError(f"--baud must be positive, got {args.baud}")
    if args.slip_usteps < 1:
        raise UserError(f"--slip-usteps must be >= 1 usteps, got {args.slip_usteps}")
    if args.max_step is not None and args.max_step < 0:
        raise UserError(f"--max-step must be >= 0 usteps, got {args.max_step}")
    if args.pty == "" and args.close_for is not None:
        raise UserError("--close-for with --pty needs a LINK path (--pty /tmp/pc1) so that "
                        "the tracker finds the new pty")
    opts = Pc1Options(
        baud=args.baud, heartbeat_hz=args.heartbeat_hz, pc2_lost_s=args.pc2_lost,
        move_time_s=args.move_time, ack_delay_s=args.ack_delay, max_step=args.max_step,
        hw_trigger=not args.no_trigger_line,
        drop_rx=args.drop_rx, drop_tx=args.drop_tx, corrupt_rx=args.corrupt_rx,
        corrupt_tx=args.corrupt_tx, dup_ack=args.dup_ack, slip=args.slip,
        slip_usteps=args.slip_usteps,
        close_after_s=args.close_after, close_for_s=args.close_for,
        duration_s=args.duration, seed=args.seed, print_rate_hz=args.print_rate,
        quiet=args.quiet,
    )
    # prints as it runs and the summary at the end
    run_pc1_emulator(opts, port=args.port, pty_link=Path(args.pty) if args.pty else None,
                     log_path=args.log, summary_path=args.summary,
                     motor_state_path=args.motor_state)
    return 0


__all__ = ["add_parsers", "run_sim_pc1"]
