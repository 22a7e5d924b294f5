"""Laser calibration files: the one reader and writer (JSON documents, which are also YAML).

A laser file gives the scan rig's laser in one of three forms:

* the exact model (``calibrate-laser``, the default): ``{"format": "dozervision-laser-exact",
  "version": 1, "model": "exact", "geometry": {...}, "fit": {...}}``, the geometry being
  :meth:`~dozervision.laser.plane.LaserGeometry.to_json` (world frame, mm and deg) and ``fit``
  the residual summary of :meth:`~dozervision.laser.calibration.LaserCalibration.to_json`;
* a bare geometry: a :meth:`~dozervision.laser.plane.LaserGeometry.to_json` document without
  ``format`` (a synthetic scan's ``truth/laser.json``);
* the reference model (``calibrate-laser --model reference``, A.24-A.30): ``{"format":
  "dozervision-reference-model", ...}``, keys in
  :data:`dozervision.laser.reference_model.JSON_KEYS`.

Reading needs numpy only (neither scipy, which the fits use, nor OpenCV), so a command that
only reads a calibration starts fast; importing this module loads only the geometry's. Every
bad file is a one-line :class:`UserError` naming it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from dozervision.errors import UserError
from dozervision.laser.plane import LaserGeometry

if TYPE_CHECKING:
    from dozervision.config import RigConfig
    from dozervision.laser.calibration import LaserCalibration
    from dozervision.laser.reference_model import ReferenceModel

__all__ = [
    "DEFAULT_LASER_FILE",
    "EXACT_FORMAT",
    "EXACT_VERSION",
    "ReferenceLaser",
    "load_laser",
    "load_laser_geometry",
    "save_laser_calibration",
    "write_laser_file",
]

EXACT_FORMAT = "dozervision-laser-exact"
EXACT_VERSION = 1
#: where ``calibrate-laser`` writes and ``reprocess`` looks by default (relative to the working
#: directory)
DEFAULT_LASER_FILE = Path("calib/laser.yaml")


@dataclass(frozen=True)
class ReferenceLaser:
    """A reference-model calibration (A.24-A.30) and the rig's nominal geometry, which only
    orients the stripe and sizes the bridges between stripes (the model has no planes)."""

    model: ReferenceModel
    nominal: LaserGeometry


def write_laser_file(doc: dict, path: str | os.PathLike) -> Path:
    """Write a laser file's document as indented JSON, atomically
    (:func:`dozervision.outputs.write_text`: a full disk or an interruption leaves the old
    file); returns the path. An unwritable path is a one-line :class:`UserError` naming it.
    """
    from dozervision.outputs import write_text

    return write_text(Path(path), json.dumps(doc, indent=1) + "\n")


def save_laser_calibration(cal: LaserCalibration, path: str | os.PathLike) -> Path:
    """Write an exact-model calibration (:meth:`LaserCalibration.to_json`); returns the path."""
    return write_laser_file(cal.to_json(), path)


def _read_document(p: Path) -> Any:
    try:
        return json.loads(p.read_text())
    except FileNotFoundError:
        raise UserError(f"{p}: laser calibration file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise UserError(f"{p}: cannot read laser calibration ({exc})") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{p}: not a laser calibration (bad JSON: {exc.msg}, line "
                        f"{exc.lineno})") from None


def _geometry(doc: Any, p: Path) -> LaserGeometry:
    """The geometry of an exact-model document or a bare geometry document."""
    if isinstance(doc, dict) and "format" in doc:
        if doc.get("format") != EXACT_FORMAT:
            raise UserError(f"{p}: not an exact-model laser calibration (format "
                            f"{doc.get('format')!r})")
        version = doc.get("version")
        if not isinstance(version, int) or not 1 <= version <= EXACT_VERSION:
            raise UserError(f"{p}: laser calibration version {version!r} not supported (this "
                            f"reads {EXACT_VERSION})")
        doc = doc.get("geometry")
    return LaserGeometry.from_json(doc, str(p))


def load_laser_geometry(path: str | os.PathLike) -> LaserGeometry:
    """The laser geometry of an exact-model file (:func:`save_laser_calibration`) or of a bare
    :meth:`LaserGeometry.to_json` document (a synthetic scan's ``truth/laser.json``).

    A missing, unreadable or malformed file is a one-line :class:`UserError` naming it.
    """
    p = Path(path)
    return _geometry(_read_document(p), p)


def load_laser(path: str | os.PathLike, rig: RigConfig | None = None
               ) -> LaserGeometry | ReferenceLaser:
    """Any laser file: the geometry of an exact-model or bare-geometry file (as
    :func:`load_laser_geometry`), or a :class:`ReferenceLaser` for a reference-model file,
    with the nominal geometry of ``rig`` (default: the packaged rig).

    A missing, unreadable or malformed file is a one-line :class:`UserError` naming it.
    """
    from dozervision.laser.reference_model import JSON_FORMAT, ReferenceModel

    p = Path(path)
    doc = _read_document(p)
    if isinstance(doc, dict) and doc.get("format") == JSON_FORMAT:
        try:
            model = ReferenceModel.from_json(doc, str(p))
        except ValueError as exc:  # the message names the file
            raise UserError(str(exc)) from None
        return ReferenceLaser(model, LaserGeometry.from_rig(rig))
    return _geometry(doc, p)
