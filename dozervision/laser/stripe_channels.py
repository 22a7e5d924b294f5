"""Colour input of the stripe extractor: which image of a colour frame carries the laser.

A laser-on frame may be grey (H, W) or colour (H, W, 3), BGR as OpenCV reads it. The extractor
works on one or more *signals*, grey images in which the laser is bright
(:func:`laser_signals`); the ``channel`` rule says which:

- ``"grey"``: the frame converted to grey (``cv2.COLOR_BGR2GRAY``, 0.299 R + 0.587 G + 0.114 B);
- ``"red"``, ``"green"``, ``"blue"``: that channel alone;
- ``"auto"`` (the default): two signals, the grey frame and the laser colour's *excess*,
  ``c - (o1 + o2) / 2`` for the laser's channel ``c`` and the other two ``o1, o2`` (saturating
  at 0). The laser colour comes from the rig's wavelength (:func:`laser_colour`: below
  490 nm blue, below 570 nm green, else red) or, without one, from the frame: the channel
  whose excess has the highest 99.9th percentile. The excess finds a faint coloured line on a
  bright or cluttered background (a red line on a white wall is darker than the wall in grey);
  grey finds the white, saturated core of a strong one, where the excess is 0. The stripe is
  chosen among the candidates of both, line by line, along a continuous path
  (:mod:`dozervision.laser.stripe_path`). Each point is then *measured* in the laser's own
  channel ``c`` (a third signal, not searched) where neither that channel nor the signal it
  was found in clips on it (a red laser's light is all in the red channel, grey dilutes it
  with the noise of green and blue; a white, saturated core is measured where it was found).

A grey frame has one signal, itself (any ``channel`` but ``"grey"`` or ``"auto"`` is then an
error). Levels are the frame's own (0-255 for 8-bit).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["CHANNELS", "Signal", "laser_colour", "laser_signals"]

#: the ``channel`` rule's names (``dozervision stripe --channel``)
CHANNELS: tuple[str, ...] = ("auto", "grey", "red", "green", "blue")

_BGR_INDEX = {"blue": 0, "green": 1, "red": 2}


@dataclass(frozen=True, eq=False)
class Signal:
    """One grey image the laser is bright in: ``name`` (``"grey"``, ``"red"``, ...,
    ``"red-excess"``), its laser-on and laser-off images (same shape and dtype; ``off`` None
    without a laser-off frame); ``search`` False: only measured in, not searched."""

    name: str
    on: np.ndarray
    off: np.ndarray | None
    search: bool = True


def laser_colour(wavelength_nm: float) -> str:
    """The camera channel a laser of ``wavelength_nm`` nm lights: ``"blue"`` below 490 nm,
    ``"green"`` below 570 nm, else ``"red"`` (a Bayer camera's red filter passes the near
    infrared too)."""
    if wavelength_nm < 490.0:
        return "blue"
    if wavelength_nm < 570.0:
        return "green"
    return "red"


def _excess(img: np.ndarray, colour: str) -> np.ndarray:
    """``c - (o1 + o2) / 2``, saturating at 0, in the image's dtype."""
    c = _BGR_INDEX[colour]
    o1, o2 = (i for i in range(3) if i != c)
    others = cv2.addWeighted(img[..., o1], 0.5, img[..., o2], 0.5, 0.0)
    return cv2.subtract(np.ascontiguousarray(img[..., c]), others)


def _guessed_colour(img: np.ndarray) -> str:
    """The channel whose excess is highest (99.9th percentile, on every 4th pixel)."""
    sub = np.ascontiguousarray(img[::4, ::4])
    levels = {name: float(np.percentile(_excess(sub, name), 99.9)) for name in _BGR_INDEX}
    return max(levels, key=levels.get)


def laser_signals(on: np.ndarray, off: np.ndarray | None, channel: str = "auto",
                  wavelength_nm: float | None = None) -> tuple[Signal, ...]:
    """The signals of a frame by the ``channel`` rule (module docstring); ValueError on a
    wrong ``channel`` or shape."""
    if channel not in CHANNELS:
        raise ValueError(f"channel must be one of {', '.join(CHANNELS)}, got {channel!r}")
    on = np.asarray(on)
    if off is not None and np.shape(off) != on.shape:
        raise ValueError(f"laser-on image is {on.shape}, laser-off image is {np.shape(off)}")
    if on.ndim == 2:
        if channel not in ("grey", "auto"):
            raise ValueError(f"channel {channel!r} needs a colour image, got a grey one")
        return (Signal("grey", on, off),)
    if on.ndim != 3 or on.shape[2] not in (3, 4):
        raise ValueError(f"expected a grey or colour image, got shape {on.shape}")
    on = on[..., :3]
    off = None if off is None else np.asarray(off)[..., :3]

    def grey(img):
        return None if img is None else cv2.cvtColor(np.ascontiguousarray(img),
                                                     cv2.COLOR_BGR2GRAY)

    if channel == "grey":
        return (Signal("grey", grey(on), grey(off)),)
    if channel in _BGR_INDEX:
        i = _BGR_INDEX[channel]
        return (Signal(channel, np.ascontiguousarray(on[..., i]),
                       None if off is None else np.ascontiguousarray(off[..., i])),)
    colour = laser_colour(wavelength_nm) if wavelength_nm is not None else _guessed_colour(on)
    exc = Signal(f"{colour}-excess", _excess(on, colour),
                 None if off is None else _excess(off, colour))
    i = _BGR_INDEX[colour]
    own = Signal(colour, np.ascontiguousarray(on[..., i]),
                 None if off is None else np.ascontiguousarray(off[..., i]), search=False)
    return (Signal("grey", grey(on), grey(off)), exc, own)
