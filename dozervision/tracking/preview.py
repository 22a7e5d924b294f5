"""The tracker's preview: the ROI, the fitted target edges and the heading arrow (Fig. A.6).

:func:`draw` is pure (grey frame + result -> BGR image); :class:`PreviewWriter` writes the
pictures to a directory of PNGs or to a video file.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from dozervision.errors import UserError
from dozervision.tracking.tracker import FrameResult

_ROI = (0, 200, 255)  # BGR: orange
_LARGE = (80, 220, 80)
_SMALL = (255, 200, 0)
_CAND = (160, 160, 160)
_ARROW = (0, 0, 255)
_SHIFT = 4  # drawing with 1/16 px precision


def _pt(u: float, v: float) -> tuple[int, int]:
    return (int(round(u * (1 << _SHIFT))), int(round(v * (1 << _SHIFT))))


def draw(grey: np.ndarray, result: FrameResult) -> np.ndarray:
    """A BGR picture of one frame with what the tracker found."""
    img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    u0, v0, u1, v1 = result.roi
    cv2.rectangle(img, (u0, v0), (u1 - 1, v1 - 1), _ROI, 1)
    for b in result.candidates:
        (cu, cv_), (w, h), ang = b.ellipse.as_cv()
        cv2.ellipse(img, _pt(cu, cv_), _pt(w / 2, h / 2), ang, 0, 360, _CAND, 1, cv2.LINE_AA,
                    _SHIFT)
    pose = result.pose
    if pose is not None:
        for fit, colour in ((pose.large, _LARGE), (pose.small, _SMALL)):
            _, (w, h), ang = fit.ellipse.as_cv()
            u, v = fit.centre_px  # the image of the fitted circle's centre
            cv2.ellipse(img, _pt(u, v), _pt(w / 2, h / 2), ang, 0, 360, colour, 1,
                        cv2.LINE_AA, _SHIFT)
            cv2.drawMarker(img, (int(round(u)), int(round(v))), colour, cv2.MARKER_CROSS, 7, 1)
        (lu, lv), (su, sv) = pose.large.centre_px, pose.small.centre_px
        tip = (su + 0.6 * (su - lu), sv + 0.6 * (sv - lv))
        cv2.arrowedLine(img, _pt(lu, lv), _pt(*tip), _ARROW, 2, cv2.LINE_AA, _SHIFT, 0.2)
        text = (f"{result.frame} {result.status}  x_c {pose.x_c_mm:.1f} y_c {pose.y_c_mm:.1f} mm"
                f"  heading {pose.heading_deg:.2f} deg")
    else:
        text = f"{result.frame} {result.status}"
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                cv2.LINE_AA)
    return img


VIDEO_SUFFIXES = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "mp4v"}


class PreviewWriter:
    """Writes preview pictures: DIR -> ``DIR/preview_000123.png``; FILE.mp4 or .avi -> a video."""

    def __init__(self, target: Path | str, fps: float, size: tuple[int, int]) -> None:
        self.target = Path(target)
        self._video = None
        suffix = self.target.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            self.target.parent.mkdir(parents=True, exist_ok=True)
            fourcc = cv2.VideoWriter_fourcc(*VIDEO_SUFFIXES[suffix])
            self._video = cv2.VideoWriter(str(self.target), fourcc, max(fps, 1.0), size)
            if not self._video.isOpened():
                raise UserError(f"{self.target}: cannot write a {suffix} video here")
        elif suffix:
            raise UserError(
                f"{self.target}: --preview takes a directory or a video file "
                f"({', '.join(sorted(VIDEO_SUFFIXES))})")
        else:
            try:
                self.target.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise UserError(f"{self.target}: cannot create the preview directory: "
                                f"{exc.strerror}") from None

    def write(self, picture: np.ndarray, frame: int) -> None:
        if self._video is not None:
            self._video.write(picture)
        else:
            path = self.target / f"preview_{frame:06d}.png"
            if not cv2.imwrite(str(path), picture):
                raise UserError(f"{path}: cannot write the preview image")

    def close(self) -> None:
        if self._video is not None:
            self._video.release()
            self._video = None

