"""Calibration report: annotated corner images and a figure of per-view errors and coverage.

The pictures are made in memory (PNG bytes); :mod:`dozervision.camera.calibration_run` writes
them with the camera file, all committed together.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from dozervision.camera.calibration import CalibrationResult
from dozervision.images import encode_picture, read_grey

SUMMARY_NAME = "calibration_report.png"


def corner_picture_name(view: Path) -> str:
    """The report's annotated picture of the view image ``view``."""
    return f"{view.stem}_corners.png"


def report_names(paths: list[Path]) -> list[str]:
    """Every file name the report of the views ``paths`` writes, in order."""
    return [corner_picture_name(p) for p in paths] + [SUMMARY_NAME]


def calibration_report(
    paths: list[Path], detections: list, result: CalibrationResult, pattern: tuple[int, int],
) -> Iterator[tuple[str, bytes]]:
    """(file name, PNG bytes) of ``<view>_corners.png`` for every view (corners drawn, corner
    0 circled, the view's RMS) and of ``calibration_report.png``."""
    for path, det, view in zip(paths, detections, result.views, strict=True):
        img = cv2.cvtColor(read_grey(path), cv2.COLOR_GRAY2BGR)
        if det.found:
            cv2.drawChessboardCorners(
                img, pattern, det.corners_px.astype(np.float32).reshape(-1, 1, 2), True
            )
            c0 = tuple(int(v) for v in det.corners_px[0])
            cv2.circle(img, c0, 8, (0, 0, 255), 2)  # corner 0: the board's origin
        text = (f"rms {view.rms_px:.3f} px" if view.used else (view.dropped or "not used"))
        cv2.putText(img, text, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 255), 2)
        name = corner_picture_name(path)
        yield name, encode_picture(img, ".png", what=name)
    yield SUMMARY_NAME, summary_figure(result)


def summary_figure(result: CalibrationResult) -> bytes:
    """PNG bytes of the figure of per-view fit and held-out errors and the coverage grid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [2, 1]})
    names = [Path(v.name).stem for v in result.views]
    x = np.arange(len(names))
    rms = [v.rms_px if v.used else 0.0 for v in result.views]
    loo = [v.loo_rms_px if np.isfinite(v.loo_rms_px) else 0.0 for v in result.views]
    ax1.bar(x - 0.2, rms, 0.4, label="fit")
    ax1.bar(x + 0.2, loo, 0.4, label="held out (calibrated without the view)")
    for k, v in enumerate(result.views):
        if not v.used:
            ax1.text(k, 0, "x", ha="center", va="bottom", color="red")
    ax1.axhline(result.rms_px, color="k", lw=0.8, ls="--", label=f"overall {result.rms_px:.3f}")
    ax1.set_xticks(x, names, rotation=90, fontsize=7)
    ax1.set_ylabel("RMS 2-D reprojection error (px)")
    ax1.set_title("per-view error (x = not used)")
    ax1.legend(fontsize=8)
    w, h = result.camera.image_size
    im = ax2.imshow(result.coverage, extent=(0, w, h, 0), cmap="viridis")
    ax2.set_title("corners per image cell")
    ax2.set_xlabel("u (px)")
    ax2.set_ylabel("v (px)")
    fig.colorbar(im, ax=ax2, shrink=0.8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
