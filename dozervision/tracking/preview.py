"""The tracker's preview: the ROI, the fitted target edges and the heading arrow (Fig. A.6),
and, when given, every candidate blob with the reason it was not a target.

:func:`draw` is pure (grey frame + result -> BGR image); :class:`PreviewWriter` writes the
pictures to a directory of PNGs or to a video file, safely.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from dozervision.errors import UserError, full_disk_note
from dozervision.images import write_picture
from dozervision.native import captured, plain
from dozervision.outputs import check_outputs, check_parent, temporary_path, write_with
from dozervision.tracking.targets import Candidate
from dozervision.tracking.tracker import FrameResult

_ROI = (0, 200, 255)  # BGR: orange
_LARGE = (80, 220, 80)
_SMALL = (255, 200, 0)
_CAND = (160, 160, 160)
_ARROW = (0, 0, 255)
_REJECT = (60, 60, 230)  # a rejected candidate's outline and reason
_SHIFT = 4  # drawing with 1/16 px precision


def _pt(u: float, v: float) -> tuple[int, int]:
    return (int(round(u * (1 << _SHIFT))), int(round(v * (1 << _SHIFT))))


def draw(grey: np.ndarray, result: FrameResult,
         candidates: Sequence[Candidate] | None = None) -> np.ndarray:
    """A BGR picture of one frame with what the tracker found; with ``candidates``
    (:func:`dozervision.tracking.candidates.frame_candidates`) each one's outline and, for a
    rejected one, its reason (red) instead of the tracker's own candidate outlines."""
    img = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)
    u0, v0, u1, v1 = result.roi
    cv2.rectangle(img, (u0, v0), (u1 - 1, v1 - 1), _ROI, 1)
    if candidates is None:
        for b in result.candidates:
            _outline(img, b.ellipse.as_cv(), _CAND)
    else:
        _draw_reasons(img, candidates)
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


def _outline(img: np.ndarray, ellipse, colour: tuple[int, int, int]) -> None:
    (cu, cv_), (w, h), ang = ellipse
    cv2.ellipse(img, _pt(cu, cv_), _pt(w / 2, h / 2), ang, 0, 360, colour, 1, cv2.LINE_AA,
                _SHIFT)


def _draw_reasons(img: np.ndarray, candidates: Sequence[Candidate]) -> None:
    """Each candidate's outline; a rejected one's reason beside it (red)."""
    for c in candidates:
        accepted = c.reason in ("", "target")
        _outline(img, c.ellipse.as_cv(), _CAND if accepted else _REJECT)
        if accepted:
            continue
        org = (int(c.ellipse.u_px + 0.5 * c.ellipse.major_px) + 2, int(c.ellipse.v_px) + 4)
        cv2.putText(img, c.reason, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 2,
                    cv2.LINE_AA)
        cv2.putText(img, c.reason, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35, _REJECT, 1,
                    cv2.LINE_AA)


VIDEO_SUFFIXES = {".mp4": "mp4v", ".avi": "MJPG", ".mkv": "mp4v"}


def check_preview_target(target: Path, inputs: Iterable[Path] = ()) -> None:
    """Refuse, before any work, a ``--preview`` that cannot be written: a video file as
    :func:`dozervision.outputs.check_outputs` says (not a directory, device or input; an
    existing, writable directory), a directory that is a file, or a missing or read-only
    parent. Another suffix than a video's is an error."""
    suffix = target.suffix.lower()
    if suffix in VIDEO_SUFFIXES:
        check_outputs([target], inputs)
        return
    if suffix:
        raise UserError(
            f"{target}: --preview takes a directory or a video file "
            f"({', '.join(sorted(VIDEO_SUFFIXES))})")
    if target.exists():
        if not target.is_dir():
            raise UserError(f"{target}: --preview names a directory here, and this is a file")
        if not os.access(target, os.W_OK | os.X_OK):
            raise UserError(f"{target}: the preview directory is not writable")
        return
    check_parent(target)


class PreviewWriter:
    """Writes preview pictures: DIR -> ``DIR/preview_000123.png``; FILE.mp4 or .avi -> a video.

    Every PNG is encoded in memory and written safely (a temporary file, fsync, rename). A
    video is written to a temporary file beside its target and, at :meth:`close`, checked (it
    must decode, with every frame written) and renamed into place; a video that fails is
    removed, never left broken. What FFmpeg and libpng print is captured: a failure is one
    :class:`UserError` line naming the file.
    """

    def __init__(self, target: Path | str, fps: float, size: tuple[int, int]) -> None:
        self.target = Path(target)
        self.frames = 0
        self._video = None
        self._tmp: Path | None = None
        check_preview_target(self.target)
        suffix = self.target.suffix.lower()
        if suffix in VIDEO_SUFFIXES:
            self._tmp = temporary_path(self.target)
            fourcc = cv2.VideoWriter_fourcc(*VIDEO_SUFFIXES[suffix])
            with captured() as noise:  # FFmpeg's notes on the codec tag
                self._video = cv2.VideoWriter(str(self._tmp), fourcc, max(fps, 1.0), size)
            if not self._video.isOpened():
                self._discard()
                why = f" ({plain(noise[-1])})" if noise else ""
                raise UserError(f"{self.target}: cannot write a {suffix} video here{why}")
        else:
            try:
                self.target.mkdir(exist_ok=True)
            except OSError as exc:
                raise UserError(f"{self.target}: cannot create the preview directory: "
                                f"{exc.strerror}") from None

    def write(self, picture: np.ndarray, frame: int) -> None:
        """Add the picture of frame number ``frame``; a failed write is a :class:`UserError`."""
        if self._video is not None:
            with captured() as noise:
                self._video.write(picture)
            if noise:  # FFmpeg says nothing while frames are written well
                self._discard()
                raise UserError(f"{self.target}: cannot write the preview video "
                                f"({plain(noise[-1])})"
                                f"{full_disk_note(self.target)}")
        else:
            write_picture(self.target / f"preview_{frame:06d}.png", picture)
        self.frames += 1

    def close(self) -> None:
        """Finish the video: check it and put it in place (the PNGs are in place already)."""
        if self._video is None:
            return
        video, tmp = self._video, self._tmp
        self._video = None
        with captured() as noise:
            video.release()
        if self.frames == 0:
            self._discard()
            return
        assert tmp is not None

        def check(path: Path) -> None:
            n = _decodable_frames(path)
            if n < self.frames:
                why = f"{plain(noise[-1])}; " if noise else ""
                raise UserError(f"{self.target}: cannot write the preview video ({why}"
                                f"{n} of {self.frames} frames readable){full_disk_note(path)}")

        try:
            write_with(self.target, lambda dest: os.replace(tmp, dest), check=check)
        finally:
            self._discard()

    def _discard(self) -> None:
        if self._video is not None:
            with captured():
                self._video.release()
            self._video = None
        if self._tmp is not None:
            self._tmp.unlink(missing_ok=True)


def _decodable_frames(path: Path) -> int:
    """How many frames the video file ``path`` holds, by its container, if its first and last
    frames decode (0 if it does not open or they do not)."""
    with captured():
        cap = cv2.VideoCapture(str(path))
        try:
            if not cap.isOpened() or not cap.read()[0]:
                return 0
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            if n > 1:
                cap.set(cv2.CAP_PROP_POS_FRAMES, n - 1)
                if not cap.read()[0]:
                    return 0
            return max(n, 1)
        finally:
            cap.release()
