"""The material one bulldozing pass moved: two height-map files compared, with pictures.

The engine of ``dozervision diff``: both maps are read (:func:`~dozervision.laser.
heightmap_files.load_npz`), must lie on the same grid (no resampling), and are compared over
the cells known in both (measured, or filled between two stripes unless ``measured_only``):
:func:`~dozervision.laser.heightmap.volume_change` in cm^3. The pictures are ``diff.png``
(post - pre per cell, :func:`~dozervision.laser.heightmap_files.save_difference_png`) and
``diff_mean_height.png`` (the mean height along X before and after,
:func:`~dozervision.laser.heightmap_files.plot_mean_height_along_x`). World frame, mm.

``align``: POST is first brought onto PRE on their bare floor (point-to-plane ICP,
:func:`dozervision.laser.cloud.align_on_floor`; its vertical part applied to every cell,
:func:`~dozervision.laser.cloud.apply_alignment`), for a scan camera bumped between the scans;
the volumes and pictures are then those of the aligned POST.

The pictures' directory is created if need be and both pictures are checked before either map
is read (:func:`dozervision.outputs.check_outputs`: not a directory or a device, not PRE or
POST, the directory writable), then written together (:class:`dozervision.outputs.OutputSet`):
on a full disk neither old picture is replaced.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from dozervision.errors import UserError, os_reason
from dozervision.laser.heightmap import GridMismatchError, HeightMap, VolumeChange, volume_change

if TYPE_CHECKING:
    from dozervision.laser.cloud import FloorAlignment

__all__ = ["DIFF_MEAN_HEIGHT_NAME", "DIFF_NAME", "HeightDiff", "diff_height_maps"]

DIFF_NAME = "diff.png"
DIFF_MEAN_HEIGHT_NAME = "diff_mean_height.png"


@dataclass(frozen=True, eq=False)
class HeightDiff:
    """Two height maps compared: the files, the maps (``post`` aligned when ``alignment``),
    the volume change, whether only measured cells were compared, the pictures written, and
    the floor alignment (None: not asked for)."""

    pre_path: Path
    post_path: Path
    pre: HeightMap
    post: HeightMap
    change: VolumeChange
    measured_only: bool
    pictures: tuple[Path, ...]
    alignment: FloorAlignment | None = None

    def as_dict(self) -> dict:
        """The machine-readable summary (``diff --json``): fractions 0..1, cm^3, mm."""
        return {
            "pre": str(self.pre_path), "post": str(self.post_path),
            "pre_measured_fraction": self.pre.coverage,
            "post_measured_fraction": self.post.coverage,
            "measured_only": self.measured_only,
            "compared_filled_fraction": self.change.fraction_compared_filled,
            **self.change.as_dict(), "pictures": [str(p) for p in self.pictures],
            "alignment": None if self.alignment is None else self.alignment.as_dict(),
        }


def diff_height_maps(
    pre_path: str | os.PathLike, post_path: str | os.PathLike, *, threshold_mm: float = 0.0,
    measured_only: bool = False, picture_dir: str | os.PathLike | None = None,
    pictures: bool = True, align: bool = False,
) -> HeightDiff:
    """Compare the height maps of two ``.npz`` files, before and after a pass.

    ``threshold_mm``: changes of at most this per cell are ignored in removed and added;
    ``measured_only``: compare only cells measured in both (not filled ones); ``pictures``:
    write ``diff.png`` and ``diff_mean_height.png`` into ``picture_dir`` (default: POST's
    directory); ``align``: align POST onto PRE on their bare floor first (see the module's
    description). Different grids, no cell known in both and (with ``align``) too little bare
    floor known in both are one-line :class:`UserError` s.
    """
    from dozervision.laser.heightmap_files import load_npz

    pre_path, post_path = Path(pre_path), Path(post_path)
    out = Path(picture_dir) if picture_dir is not None else post_path.parent
    if pictures and pre_path.is_file() and post_path.is_file():  # else load_npz says why
        _check_pictures(out, (pre_path, post_path))
    pre, post = load_npz(pre_path), load_npz(post_path)
    use_filled = not measured_only
    alignment = None
    try:
        pre.grid.check_same(post.grid)
    except GridMismatchError as exc:
        raise UserError(f"{pre_path} and {post_path}: {exc}; grid both scans with the same "
                        "cell size and task space (the rig config's heightmap.cell_size)") from None
    if align:
        from dozervision.laser.cloud import align_on_floor, apply_alignment

        try:
            alignment = align_on_floor(pre, post)
        except UserError as exc:
            raise UserError(f"{pre_path} and {post_path}: {exc}") from None
        post = apply_alignment(post, alignment)
    vc = volume_change(pre, post, threshold_mm, use_filled)
    if vc.cells_compared == 0:
        raise UserError(f"{pre_path} and {post_path}: no cell is known in both height maps")
    written: tuple[Path, ...] = ()
    if pictures:
        from dozervision.laser.heightmap_files import difference_png, mean_height_png
        from dozervision.outputs import OutputSet

        title = (f"{pre_path.name} -> {post_path.name}: removed {vc.removed_cm3:.1f} cm^3, "
                 f"added {vc.added_cm3:.1f} cm^3, net {vc.net_cm3:+.1f} cm^3")
        with OutputSet(out) as files:
            files.write_bytes(DIFF_NAME, difference_png(pre, post, title, use_filled))
            files.write_bytes(DIFF_MEAN_HEIGHT_NAME, mean_height_png(
                [pre, post], labels=[f"pre ({pre_path.name})", f"post ({post_path.name})"],
                title="mean height across Y, per X, before and after"))
        written = (out / DIFF_NAME, out / DIFF_MEAN_HEIGHT_NAME)
    return HeightDiff(pre_path, post_path, pre, post, vc, bool(measured_only), written, alignment)


def _check_pictures(out: Path, inputs: tuple[Path, ...]) -> None:
    """Create the pictures' directory ``out`` if need be and check both pictures can be
    written there (one-line UserError otherwise)."""
    from dozervision.outputs import check_outputs

    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: not a directory (-o names the directory of the pictures)")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create the directory ({os_reason(exc)})") from None
    check_outputs([out / DIFF_NAME, out / DIFF_MEAN_HEIGHT_NAME], inputs)
