"""argparse value types for the commands: a number within bounds, one clear message if not."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def number(
    what: str, *, integer: bool = False, low: float | None = None, high: float | None = None,
    low_open: bool = False,
) -> Callable[[str], float]:
    """A type that parses ``what`` (e.g. "a time in s") in [low, high] (low excluded if open).

    Non-finite values are refused. The message says what was expected and what was given.
    """

    def parse(text: str) -> float:
        try:
            v = int(text) if integer else float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got '{text}'") from None
        bad = not math.isfinite(v)
        bad |= low is not None and (v <= low if low_open else v < low)
        bad |= high is not None and v > high
        if bad:
            bounds = []
            if low is not None:
                bounds.append(f"{'>' if low_open else '>='} {low:g}")
            if high is not None:
                bounds.append(f"<= {high:g}")
            raise argparse.ArgumentTypeError(
                f"expected {what} {' and '.join(bounds)}, got '{text}'".replace("  ", " "))
        return v

    return parse


#: the value types several commands share
positive = number("a positive number", low=0, low_open=True)
positive_int = number("a whole number", integer=True, low=1)
_any = number("a number")


def add_camera_settings(p: argparse.ArgumentParser, exposure_default: str = "the driver's"
                        ) -> None:
    """``--exposure US``, ``--gain DB``, ``--white-balance K``: a live camera's settings fixed
    for the run (:class:`dozervision.tracking.sources.CameraSettings`)."""
    p.add_argument("--exposure", type=positive, default=None, metavar="US",
                   help=f"fixed exposure, us (default: {exposure_default})")
    p.add_argument("--gain", type=_any, default=None, metavar="DB", help="fixed gain, dB")
    p.add_argument("--white-balance", type=positive, default=None, metavar="K",
                   help="fixed white balance, K")
