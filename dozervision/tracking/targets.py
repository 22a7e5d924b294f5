"""Finding and measuring the robot's two circular targets in a tracking-camera image (A.2.2).

The pipeline, per image region:

1. **Segment** bright blobs (dark ones with ``polarity = "dark"``: the image is inverted, so
   everything below speaks of bright targets): a grey level between target and local
   background, from a coarse map of local peak and local mean (:func:`local_level`); a fixed
   level from the rig config overrides it.
2. **Contours** with their holes (``RETR_CCOMP``): a blob with a hole (a ring, a roll of tape)
   is rejected, never reported as a filled disc.
3. **Ellipse fit** (``fitEllipseDirect``) on contours with enough points, then rejection of what
   cannot be a target at that place in the image: axis lengths against the size each target
   must have there (camera model + diameters + target height), axis ratio, and how well the blob
   fills its ellipse.
4. **Sub-pixel edge**: the grey profile along the ellipse normal is sampled at many points of
   the edge and the crossing of the mid-level between the target's plateau and the local
   background is found on each profile (binary contours bottom out near 0.08 px).
5. **True centre**: the centre of an image ellipse is not the image of the circle's centre
   (perspective and lens distortion). The edge points are undistorted, mapped onto the target
   plane Z = h (exact ray-plane intersection, the generalised A.10-A.16) and a circle is fitted
   there. Its centre is the target's world position; its radius checks the target's identity.
6. **Tilted plate**: when those points are not a circle (the plate is tilted: the robot pitches
   and rolls on the pile), the circle is fitted on a tilted plane through the centre instead:
   the cone of the edge rays gives the plate's normal and the ray of the circle's true centre
   (closed form, :func:`_tilted_fits`); the centre is where that ray meets Z = h.

Every candidate a search looks at can be explained (:func:`survey`): its shape and the reason
it was rejected, for the candidates log and the preview.

Everything here is a pure function of its inputs. Pixel coordinates are full-image (u right,
v down, pixel centres at integers); world coordinates are the rig's (mm, Z up).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np

from dozervision.camera.model import CameraModel

__all__ = [
    "REASONS",
    "Blob",
    "Candidate",
    "Ellipse",
    "Finder",
    "PlaneMapper",
    "TargetFit",
    "TargetGeometry",
    "agree_tilt",
    "detect_blobs",
    "find_blobs",
    "halve",
    "local_level",
    "refine_targets",
    "survey",
]


@dataclass(frozen=True)
class Ellipse:
    """An image ellipse: centre (u, v) px, full axis lengths px, rotation of the first axis deg."""

    u_px: float
    v_px: float
    width_px: float
    height_px: float
    angle_deg: float

    @property
    def major_px(self) -> float:
        return max(self.width_px, self.height_px)

    @property
    def minor_px(self) -> float:
        return min(self.width_px, self.height_px)

    def as_cv(self) -> tuple[tuple[float, float], tuple[float, float], float]:
        """The OpenCV RotatedRect tuple, for drawing."""
        return (self.u_px, self.v_px), (self.width_px, self.height_px), self.angle_deg


@dataclass(frozen=True)
class Blob:
    """A bright blob that passed the shape checks; ``kind`` is "large" or "small"."""

    kind: str
    ellipse: Ellipse
    expected_px: float  # expected image diameter of a target of this kind here
    fill: float  # blob area / ellipse area


@dataclass(frozen=True)
class TargetFit:
    """One measured target.

    ``centre_mm`` is the circle centre on the target plane (world X, Y, Z mm); ``centre_px`` its
    image (distorted pixels); ``radius_mm`` the fitted radius, ``residual_mm`` the RMS distance of
    the edge points from the circle; ``level_in``/``level_out`` the grey levels of the target's
    plateau and of its local background (the next frame's threshold is their mean).
    ``tilt_deg`` is the plate's tilt from the horizontal (0 when the edge points on the
    horizontal plane Z = h are a circle: no ellipse in them, :data:`TILT_F`) and ``normal`` its
    upward unit normal (world). A tilted circle's outline fits two plates (the second one
    mirrored about the line of sight): ``tilt_ambiguous`` says both are plausible, the more
    level one is this fit and the other one is ``alternative`` (a TargetFit of its own, with
    its own centre); :func:`agree_tilt` picks, for a pair, the two plates that agree.
    """

    kind: str
    centre_mm: tuple[float, float, float]
    centre_px: tuple[float, float]
    radius_mm: float
    residual_mm: float
    n_edge: int
    level_in: float
    level_out: float
    ellipse: Ellipse
    edge_px: np.ndarray | None = None  # (K, 2) sub-pixel edge points used, if asked for
    tilt_deg: float = 0.0
    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    tilt_ambiguous: bool = False
    alternative: TargetFit | None = None
    #: the edge points of ``edge_px`` mapped onto Z = h (complex x + i y, mm), if asked for
    edge_plane: np.ndarray | None = None
    #: a level fit's rim about ``centre_mm``, if the edges were asked for: the mean radius of
    #: ``rim_plane`` (mm) and its second harmonic as a complex amplitude of e^{2i theta}
    #: (mm, world angles; :func:`~dozervision.tracking.target_height.measure_rims`)
    rim: tuple[float, complex] | None = None
    #: the rim points the heights are measured from, if the edges were asked for: on each of
    #: ``edge_px``'s profiles the centroid of the grey level's fall across the edge
    #: (:data:`_RIM_WINDOW_PX`), mapped onto Z = h (complex x + i y, mm)
    rim_plane: np.ndarray | None = None
    #: a fit accepted as level whose cone was solved too (a plate fitted as tilted in the same
    #: search): the more level plate its outline allows (its upward unit normal); the fit's own
    #: ``normal`` stays vertical. :func:`agree_tilt` matches plates on it
    cone_normal: tuple[float, float, float] | None = None


@dataclass(frozen=True)
class TargetGeometry:
    """What a target must look like: diameters and height in mm, and the tolerances.

    ``size_tolerance`` bounds the blob's axes against the expected image diameter (relative);
    ``radius_tolerance`` bounds the refined circle's radius against the true one (relative; it
    also absorbs the target height changing by ``height_variation_mm``). ``max_residual_mm``
    bounds the RMS distance of the edge points from the fitted circle (on the horizontal plane,
    or on the tilted plate's plane); a plate may be tilted up to ``max_tilt_deg``.
    ``polarity``: "bright" targets on a darker background or "dark" ones on a lighter one.
    ``level_min_contrast`` (grey levels) and
    ``level_relative`` (of the strongest target-sized contrast in the frame): the automatic
    levels' floors (:func:`local_level`).
    """

    large_diameter_mm: float
    small_diameter_mm: float
    height_mm: float
    height_variation_mm: float = 30.0
    size_tolerance: float = 0.25
    min_axis_ratio: float = 0.75
    fill_range: tuple[float, float] = (0.85, 1.12)
    radius_tolerance: float = 0.04
    max_residual_mm: float = 0.6
    min_edge_fraction: float = 0.85
    min_contrast: float = 20.0
    max_tilt_deg: float = 40.0
    polarity: str = "bright"
    level_min_contrast: float = 40.0
    level_relative: float = 0.4

    def __post_init__(self) -> None:
        if self.polarity not in POLARITIES:
            raise ValueError(f"polarity must be one of {POLARITIES}, got {self.polarity!r}")

    def diameter_mm(self, kind: str) -> float:
        return self.large_diameter_mm if kind == "large" else self.small_diameter_mm


POLARITIES = ("bright", "dark")


class PlaneMapper:
    """Distorted pixels -> world points on a horizontal plane Z = z_mm, fast (tens of points).

    The exact ray-plane intersection of :meth:`CameraModel.pixel_to_world`, tabulated on a
    grid every :data:`TABLE_STEP_PX` px over the image and interpolated bilinearly: the map is
    smooth, so the table is within 5e-4 px of the exact mapping everywhere on the reference
    camera (a test checks 1e-3 px), and a lookup costs a few microseconds instead of an
    iterative undistortion per point. The table is filled lazily, in blocks of
    :data:`BLOCK_CELLS` cells (64 px) the first time a lookup falls in them: building it all
    took 35-90 ms at 1280x720 and about 1 s at 15 MP, while a run only ever looks up where the
    robot goes. The values are the same either way (a memo of a pure function). Also holds a
    coarse map of the plane's resolution (mm/px), every ``grid_step_px`` px (at least 1/40 of
    the image's larger side).
    """

    TABLE_STEP_PX = 2
    BLOCK_CELLS = 32

    def __init__(self, camera: CameraModel, z_mm: float, grid_step_px: int = 16) -> None:
        if not camera.has_floor_pose:
            raise ValueError("the camera has no floor pose")
        self.camera = camera
        self.z_mm = float(z_mm)
        self._k = np.asarray(camera.camera_matrix, dtype=np.float64)
        self._d = np.asarray(camera.dist_coeffs, dtype=np.float64).ravel()
        self._rt = np.asarray(camera.rotation, dtype=np.float64).T  # camera -> world
        self._origin = camera.centre_world_mm
        self._rvec = cv2.Rodrigues(np.asarray(camera.rotation, dtype=np.float64))[0]
        self._tvec = np.asarray(camera.translation_mm, dtype=np.float64).reshape(3, 1)
        w, h = camera.image_size
        s = self.TABLE_STEP_PX
        self._tu = np.arange(-s, w + 2 * s, s, dtype=np.float64)
        self._tv = np.arange(-s, h + 2 * s, s, dtype=np.float64)
        rows, cols = len(self._tv), len(self._tu)
        self._table_c = np.full(rows * cols, np.nan, dtype=np.complex128)  # X + i Y, (v, u)
        self._table_shape = (rows, cols)
        self._corners = np.array([0, 1, cols, cols + 1])  # a cell's four nodes, flat offsets
        nb = self.BLOCK_CELLS
        self._blocks = (-(-(rows - 1) // nb), -(-(cols - 1) // nb))
        self._filled = np.zeros(self._blocks[0] * self._blocks[1], dtype=bool)
        grid_step_px = max(int(grid_step_px), -(-max(w, h) // 40))
        self.grid_step_px = grid_step_px
        gu = np.arange(0, w + grid_step_px, grid_step_px, dtype=np.float64)
        gv = np.arange(0, h + grid_step_px, grid_step_px, dtype=np.float64)
        uu, vv = np.meshgrid(gu, gv)
        self.mm_per_px = self._resolution(np.stack([uu.ravel(), vv.ravel()], axis=-1)).reshape(
            uu.shape)  # (len(gv), len(gu))

    def _resolution(self, uv: np.ndarray) -> np.ndarray:
        """Size of one pixel on the plane at ``uv`` (N, 2): sqrt of its area, mm/px (as
        :meth:`CameraModel.floor_resolution_mm_per_px`)."""
        steps = np.array([[0.5, 0.0], [-0.5, 0.0], [0.0, 0.5], [0.0, -0.5]])
        xy = self._exact((uv[None, :, :] + steps[:, None, :]).reshape(-1, 2), self.z_mm)
        xy = xy.reshape(4, -1, 2)
        pu, pv = xy[0] - xy[1], xy[2] - xy[3]
        return np.sqrt(np.abs(pu[:, 0] * pv[:, 1] - pu[:, 1] * pv[:, 0]))

    @property
    def blocks_filled(self) -> float:
        """The share of the look-up table computed so far (0..1)."""
        return float(self._filled.mean())

    def _fill(self, blocks: np.ndarray) -> None:
        """Compute the table's cells (and their far corners) of the given flat block numbers."""
        nb = self.BLOCK_CELLS
        rows, cols = self._table_shape
        idx = []
        for b in blocks.tolist():
            bv, bu = divmod(b, self._blocks[1])
            r = np.arange(bv * nb, min(bv * nb + nb + 1, rows))
            c = np.arange(bu * nb, min(bu * nb + nb + 1, cols))
            idx.append((r[:, None] * cols + c[None, :]).ravel())
        flat = np.unique(np.concatenate(idx))
        flat = flat[np.isnan(self._table_c[flat].real)]
        if len(flat):
            uv = np.stack([self._tu[flat % cols], self._tv[flat // cols]], axis=-1)
            xy = self._exact(uv, self.z_mm)
            self._table_c[flat] = xy[:, 0] + 1j * xy[:, 1]
        self._filled[blocks] = True

    def resolution_mm_per_px(self, u_px: float, v_px: float) -> float:
        """Size of one pixel on the plane near (u, v), mm/px (nearest grid node)."""
        s = self.grid_step_px
        i = min(max(int(round(v_px / s)), 0), self.mm_per_px.shape[0] - 1)
        j = min(max(int(round(u_px / s)), 0), self.mm_per_px.shape[1] - 1)
        return float(self.mm_per_px[i, j])

    def _exact(self, uv: np.ndarray, z_mm: float) -> np.ndarray:
        pts = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        xy = cv2.undistortPoints(pts, self._k, self._d, None, _EYE3, _EYE3, _CRITERIA)
        xy = xy.reshape(-1, 2)
        d = xy @ self._rt[:, :2].T + self._rt[:, 2]  # un-normalised world ray directions
        s = (z_mm - self._origin[2]) / d[:, 2]
        return self._origin[:2] + s[:, None] * d[:, :2]

    def to_plane(self, uv: np.ndarray, z_mm: float | None = None) -> np.ndarray:
        """(N, 2) distorted pixels -> (N, 2) world X, Y in mm on the plane Z = z_mm.

        On the mapper's own plane (``z_mm`` None) this is the table lookup; points more than
        one table step outside the image are clamped to its border. Another plane is mapped
        exactly.
        """
        if z_mm is not None and float(z_mm) != self.z_mm:
            return self._exact(uv, float(z_mm))
        uv = np.asarray(uv, dtype=np.float64)
        xy = self.to_plane_complex(uv[:, 0] + 1j * uv[:, 1])
        return np.stack([xy.real, xy.imag], axis=-1)

    def to_plane_complex(self, uv: np.ndarray) -> np.ndarray:
        """Pixels as complex u + i v (any shape) -> world X + i Y (mm) on the mapper's plane."""
        rows, cols = self._table_shape
        inv = 1.0 / self.TABLE_STEP_PX
        fu = np.minimum(np.maximum(uv.real * inv + 1.0, 0.0), cols - 1.000001)
        fv = np.minimum(np.maximum(uv.imag * inv + 1.0, 0.0), rows - 1.000001)
        iu, iv = fu.astype(np.intp), fv.astype(np.intp)
        nb = self.BLOCK_CELLS
        blk = (iv // nb) * self._blocks[1] + iu // nb
        if not self._filled[blk].all():
            self._fill(np.unique(blk[~self._filled[blk]]))
        au, av = fu - iu, fv - iv
        g = self._table_c[(iv * cols + iu)[..., None] + self._corners]  # (..., 4) the nodes
        a, b = g[..., 0], g[..., 2]
        top = a + (g[..., 1] - a) * au
        return top + (b + (g[..., 3] - b) * au - top) * av

    def to_pixel(self, xy_mm: np.ndarray, z_mm: float | None = None) -> np.ndarray:
        """(N, 2) world X, Y on the plane -> (N, 2) distorted pixels."""
        xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
        pts = np.empty((len(xy), 3))
        pts[:, :2] = xy
        pts[:, 2] = self.z_mm if z_mm is None else float(z_mm)
        uv, _ = cv2.projectPoints(pts, self._rvec, self._tvec, self._k, self._d)
        return uv.reshape(-1, 2)


_EYE3 = np.eye(3)
_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-12)


# --- 1.-3. segmentation, contours, ellipse checks ------------------------------------------------
def halve(grey: np.ndarray, times: int) -> np.ndarray:
    """Shrink by 2**times, each output pixel the mean of a 2x2 block per halving (fast)."""
    out = grey
    for _ in range(times):
        h, w = out.shape
        out = cv2.resize(out[: h - h % 2, : w - w % 2], (w // 2, h // 2),
                         interpolation=cv2.INTER_LINEAR)
    return out


def local_level(
    grey: np.ndarray, tile_px: int, min_contrast: float = 40.0, relative_contrast: float = 0.0,
    blob_px: tuple[float, float] | None = None,
) -> np.ndarray:
    """Per-pixel grey level half-way between the local peak and the local mean.

    The image is cut into ``tile_px`` tiles; each tile's peak is the maximum over it and its
    8 neighbours (so a target on a tile border sees one consistent level), its background the
    mean over the same 3x3 tiles. The level is their mean (the WhyCon mid-level), and copes
    with a lighting gradient across the frame that defeats any single global level. Tiles
    whose contrast (peak - mean) is below ``min_contrast`` grey levels, or below
    ``relative_contrast`` times the reference contrast, get level 255 (nothing is brighter):
    the floor's texture is never as contrasted as a target on its dark plate, so in a frame
    that shows a target the floor yields no blobs. The reference is the largest contrast of
    any tile; with ``blob_px`` = (smallest, largest) size in px a target's blob can have in
    ``grey``, only that of the tiles holding a blob of that size (above the mid-levels): a
    lamp, a white pillar, or the floor lit around a dark hole is far larger than a target and
    sets no reference, so it cannot suppress a target elsewhere in the frame. Interpolated
    bilinearly between tiles; float32 of grey's shape.
    """
    h, w = grey.shape
    th, tw = -(-h // tile_px), -(-w // tile_px)
    ph, pw = th * tile_px - h, tw * tile_px - w
    g = grey if not (ph or pw) else cv2.copyMakeBorder(grey, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    peak = g.reshape(th, tile_px, tw, tile_px).max(axis=(1, 3))
    mean = cv2.resize(g, (tw, th), interpolation=cv2.INTER_AREA).astype(np.float32)
    peak = cv2.dilate(peak, _K3, borderType=cv2.BORDER_REPLICATE).astype(np.float32)
    mean = cv2.blur(mean, (3, 3), borderType=cv2.BORDER_REPLICATE)
    contrast = peak - mean
    mid = 0.5 * (peak + mean)
    reference = float(contrast.max())
    if blob_px is not None and relative_contrast > 0.0:
        reference = _target_sized_contrast(g, mid, contrast, tile_px, blob_px)
    floor = max(min_contrast, relative_contrast * reference)
    level = np.where(contrast >= floor, mid, 255.0).astype(np.float32)
    return _tiles_to_pixels(level, tile_px)[:h, :w]


def _target_sized_contrast(g: np.ndarray, mid: np.ndarray, contrast: np.ndarray,
                           tile_px: int, blob_px: tuple[float, float]) -> float:
    """The largest tile contrast under a blob of a target's size (0 if there is none)."""
    binary = cv2.compare(g, _tiles_to_pixels(mid, tile_px), cv2.CMP_GT)
    _, _, stats, centroids = cv2.connectedComponentsWithStats(binary, connectivity=8)
    size_lo, size_hi = np.minimum(stats[1:, 2], stats[1:, 3]), np.maximum(stats[1:, 2],
                                                                         stats[1:, 3])
    sel = (size_lo >= blob_px[0]) & (size_hi <= blob_px[1])
    if not sel.any():
        return 0.0
    tiles = (centroids[1:][sel] // tile_px).astype(np.intp)
    return float(contrast[tiles[:, 1], tiles[:, 0]].max())


def _tiles_to_pixels(per_tile: np.ndarray, tile_px: int) -> np.ndarray:
    th, tw = per_tile.shape
    return cv2.resize(per_tile, (tw * tile_px, th * tile_px), interpolation=cv2.INTER_NEAREST)


_K3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True)
class Finder:
    """A camera's plane mapper and the target geometry, with the size bounds derived from them.

    Built once per run (:meth:`create`); every detection function takes it. ``halvings``: how
    often the coarse search halves the image (the small target stays >= ~4 coarse px across);
    ``d_min_px``/``d_max_px``: the smallest and largest image diameter a target can have
    anywhere in the frame; ``n_min``/``n_max``: contour point counts bounding a target's.
    """

    mapper: PlaneMapper
    geometry: TargetGeometry
    halvings: int
    d_min_px: float
    d_max_px: float
    n_min: int
    n_max: int

    @classmethod
    def create(cls, mapper: PlaneMapper, geometry: TargetGeometry) -> Finder:
        res = mapper.mm_per_px
        d_small = geometry.small_diameter_mm / float(res.max())
        halvings = max(0, int(np.floor(np.log2(max(d_small / 4.0, 1.0)))))
        d_min = d_small * (1 - geometry.size_tolerance)
        d_max = geometry.large_diameter_mm / float(res.min()) * (1 + geometry.size_tolerance)
        return cls(mapper, geometry, halvings, d_min, d_max, int(2.2 * d_min), int(4.0 * d_max))

    @property
    def dark(self) -> bool:
        return self.geometry.polarity == "dark"


#: why a candidate is not a target (the candidates log's ``reason``); "" for a target found
REASONS = {
    "ring": "a blob with a hole",
    "elongated": "axis ratio below the limit",
    "fill": "does not fill its ellipse",
    "size": "neither target's size at that place",
    "edge": "too few clean edge profiles (occluded, cut by the image border, low contrast)",
    "residual": "edge points not a circle, flat or tilted",
    "tilt": "the plate would be tilted more than max_tilt",
    "radius": "circle radius not the target's",
    "unpaired": "a target, but in no pair at the centre-to-blade distance",
    "duplicate": "the same blob as another candidate",
}


@dataclass(frozen=True)
class Candidate:
    """One blob a search looked at, and what became of it.

    Position and axes in full-image px (the contour's ellipse); ``axis_ratio`` minor / major;
    ``fill`` blob area / ellipse area; ``expected_px`` the image diameter the kind must have
    there (NaN when of neither size); ``radius_mm``, ``residual_mm``, ``tilt_deg`` from the
    circle fit (NaN when it never got that far); ``reason`` a key of :data:`REASONS`, or "" for
    a target found.
    """

    kind: str
    ellipse: Ellipse
    axis_ratio: float
    fill: float
    expected_px: float
    reason: str
    radius_mm: float = float("nan")
    residual_mm: float = float("nan")
    tilt_deg: float = float("nan")


def find_blobs(
    grey: np.ndarray, offset: tuple[int, int], finder: Finder, fixed_level: float | None = None,
    rejected: list[Candidate] | None = None,
) -> list[Blob]:
    """Target candidates in ``grey`` (the search region; ``offset`` its top-left in the frame).

    Coarse to fine: on the region shrunk so the small target is ~4-8 px across, bright blobs
    of a plausible size are found with :func:`local_level` (the stones' texture averages out
    there, so the floor yields few contours); around each, the full-resolution window is
    thresholded at the local level found there and checked by :func:`detect_blobs`.
    ``fixed_level`` (the rig config's fixed threshold, a grey level of the image as it is)
    replaces the local levels. Dark targets (``polarity = "dark"``) are found in the inverted
    image. ``rejected``, if given, receives the blobs the shape checks turned down.
    """
    if finder.dark:
        grey = cv2.bitwise_not(grey)
        fixed_level = None if fixed_level is None else 255.0 - float(fixed_level)
    f = 1 << finder.halvings
    small = halve(grey, finder.halvings)
    d_lo = finder.d_min_px / f  # coarse px
    d_hi = finder.d_max_px / f
    if fixed_level is None:
        g = finder.geometry
        tile = max(4, int(round(2 * d_hi)))
        level = local_level(small, tile, g.level_min_contrast, g.level_relative,
                            (0.6 * d_lo, 1.6 * d_hi + 2))
        binary = cv2.compare(small, level, cv2.CMP_GT)
    else:
        binary = cv2.compare(small, float(fixed_level), cv2.CMP_GT)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    h, w = grey.shape
    pad = int(np.ceil(2 + f + 0.15 * d_hi * f))
    blobs: list[Blob] = []
    for c in contours:
        x, y, bw, bh = cv2.boundingRect(c)
        if min(bw, bh) < 0.6 * d_lo or max(bw, bh) > 1.6 * d_hi + 2:
            continue  # a speck of texture, or a cable / a big bright patch
        if fixed_level is None:
            lv = float(level[y + bh // 2, x + bw // 2])
        else:
            lv = float(fixed_level)
        x0, y0 = max(x * f - pad, 0), max(y * f - pad, 0)
        x1, y1 = min((x + bw) * f + pad, w), min((y + bh) * f + pad, h)
        for b in _detect(grey[y0:y1, x0:x1], (offset[0] + x0, offset[1] + y0), finder, lv,
                         rejected):
            if all(abs(b.ellipse.u_px - o.ellipse.u_px) + abs(b.ellipse.v_px - o.ellipse.v_px)
                   > 2.0 for o in blobs):
                blobs.append(b)
    return blobs


def detect_blobs(
    grey: np.ndarray, offset: tuple[int, int], finder: Finder, level: float,
    rejected: list[Candidate] | None = None,
) -> list[Blob]:
    """Filled, elliptical blobs of a target's size in ``grey`` thresholded at ``level``.

    ``offset`` is the region's top-left corner (u0, v0) in the full image; ``level`` a grey
    level of ``grey`` as it is (bright targets: above it; dark ones: below). Returns candidates
    classified "large" / "small" by their size against the size each target must have at that
    place in the image; blobs with a hole, too elongated, not filling their ellipse, or of
    neither size are dropped (into ``rejected``, if given, with their reason).
    """
    if finder.dark:
        grey, level = cv2.bitwise_not(grey), 255.0 - float(level)
    return _detect(grey, offset, finder, level, rejected)


def _detect(
    grey: np.ndarray, offset: tuple[int, int], finder: Finder, level: float,
    rejected: list[Candidate] | None,
) -> list[Blob]:
    """:func:`detect_blobs` on an image where the targets are bright."""
    _, binary = cv2.threshold(grey, level, 255, cv2.THRESH_BINARY)
    contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if hierarchy is None:
        return []
    hier = hierarchy[0]
    n_min, n_max = finder.n_min, finder.n_max  # a contour's points ~ its perimeter in px
    mapper, geometry = finder.mapper, finder.geometry
    u0, v0 = offset
    blobs: list[Blob] = []
    for i, c in enumerate(contours):
        if hier[i, 3] != -1 or not (n_min <= len(c) <= n_max):
            continue  # a hole, or a contour too short / too long for any target
        area = cv2.contourArea(c) + 0.5 * len(c)  # boundary through pixel centres: add half a px
        (cu, cv_), (ew, eh), ang = cv2.fitEllipseDirect(c)
        major, minor = max(ew, eh), min(ew, eh)
        # the fitted ellipse passes through pixel centres of the boundary: half a px inside
        ellipse = Ellipse(cu + u0, cv_ + v0, ew + 1, eh + 1, ang)
        ratio = (minor + 1) / (major + 1) if minor > 0 else 0.0
        fill = area / (np.pi / 4 * (ew + 1) * (eh + 1)) if minor > 0 else 0.0
        reason = _shape_reason(contours, hier, i, area, ratio, fill, geometry)
        kind, expected = "", float("nan")
        if not reason:
            mm_px = mapper.resolution_mm_per_px(ellipse.u_px, ellipse.v_px)
            size = 0.5 * (major + minor) + 1.0
            reason = "size"
            for k in ("large", "small"):
                exp_k = geometry.diameter_mm(k) / mm_px
                if abs(size / exp_k - 1.0) <= geometry.size_tolerance:
                    kind, expected, reason = k, exp_k, ""
                    break
        if not reason:
            blobs.append(Blob(kind, ellipse, expected, fill))
        elif rejected is not None and not _touches_border(c, grey.shape):
            rejected.append(Candidate(kind, ellipse, ratio, fill, expected, reason))
    return blobs


#: the binary contour's axis ratio may read this much low (a level above the rim's mid-level
#: shrinks the minor axis relatively more): the ratio is checked on the sub-pixel edge
_RATIO_SLACK = 0.08


def _touches_border(contour: np.ndarray, shape: tuple[int, int]) -> bool:
    """The contour reaches the edge of its window: part of a neighbour of the blob the window
    is about (that one is looked at whole in its own window)."""
    x, y, w, h = cv2.boundingRect(contour)
    return x == 0 or y == 0 or x + w >= shape[1] or y + h >= shape[0]


def _shape_reason(contours, hier, i: int, area: float, ratio: float, fill: float,
                  geometry: TargetGeometry) -> str:
    """Why contour ``i`` cannot be a target by its shape ("" if it may be one)."""
    child = hier[i, 2]
    while child != -1:
        if cv2.contourArea(contours[child]) > 0.02 * area:
            return "ring"  # a ring is not a target, however round
        child = hier[child, 0]
    if ratio < geometry.min_axis_ratio - _RATIO_SLACK:
        return "elongated"
    if not geometry.fill_range[0] <= fill <= geometry.fill_range[1]:
        return "fill"
    return ""


# --- 4.-6. sub-pixel edge, true centre, tilted plate ---------------------------------------------
_N_PROFILES = 48
_HALF_LEN_PX = 3.0
_STEP_PX = 0.25
_T = np.arange(-_HALF_LEN_PX, _HALF_LEN_PX + 1e-9, _STEP_PX)
_T_MID = (_T[:-1] + 0.5 * _STEP_PX).astype(np.float32)  # between samples: where the fall is
_T_MID_STEPS = _T_MID / np.float32(_STEP_PX)
_PHI = np.linspace(0.0, 2 * np.pi, _N_PROFILES, endpoint=False)
_CS = np.cos(_PHI) + 1j * np.sin(_PHI)  # the profiles' directions (u, v), for the sample maps
_EXP = np.exp(1j * _PHI)  # radial directions as complex numbers
_EXP2_CONJ = np.exp(-2j * _PHI)
_HARM = np.stack([_EXP, _EXP2_CONJ], axis=1)  # (P, 2): first harmonic (as an offset), second
#: how the profiles are sampled. Bicubic reduced the crossings' pixel-phase bias on the
#: synthetic rig (the climb's image-alone p95 0.95 mm instead of 1.28, the flat path's 0.21
#: instead of 0.31, before the heights were measured on the rim points, :data:`_RIM_WINDOW_PX`)
#: but overshoots on the real dot grids' sharp edges (378 of 400 dots found instead of 384)
_INTERP = cv2.INTER_LINEAR
#: the rim points of the heights are the centroid of the profile's fall within this many px
#: of its mid-level crossing (the weights taper to 0 over the last sample step). The
#: crossing of a bilinearly sampled edge moves with the edge's sub-pixel place: the mean
#: radius of the synthetic rig's large target varied by +-0.03 % with the centre's
#: sub-pixel row (0.046 % per frame in motion, 1 mm of height), and by 0.06 % more on a
#: plate seen obliquely at the view's far end; the centroid of the fall moves with neither
#: (0.021 % per frame). 1 px cuts the fall's tails (worse than the crossing), 2 px takes in
#: more noise (0.031 %). The fits keep the crossing: on the real dot grids' sharp edges the
#: centroid's points fit worse (375 of 400 dots instead of 384)
_RIM_WINDOW_PX = 1.5
_RIM_WINDOW_STEPS = np.float32(_RIM_WINDOW_PX / _STEP_PX)  # in sample steps
_END = 3  # samples averaged at each end of a profile for the plateau and background levels
_RECENTRE_PX = 0.5  # profiles more than this off the edge points' centre are sampled again
_ROWS_CACHED = 64  # blobs whose profile offsets are precomputed; more are computed per call
_ROWS = np.arange(_ROWS_CACHED * _N_PROFILES) * len(_T)  # flat offset of each profile's start


def refine_targets(
    grey: np.ndarray, offset: tuple[int, int], blobs: list[Blob], finder: Finder,
    keep_edges: bool = False,
) -> list[TargetFit | None]:
    """Sub-pixel edges and plane circle fits for ``blobs`` (one batch); None where it fails.

    ``grey`` is an image region containing the blobs, ``offset`` its top-left corner in the full
    image. For each blob, :data:`_N_PROFILES` radial grey profiles through its edge are sampled
    (bilinear, +-3 px about the blob's mean radius, 0.25 px apart; a target's image is within
    a few per cent of a circle, so radial and normal directions differ by a degree or two,
    which moves the edge point along the edge, not across it). On each profile the edge is
    the crossing of the mid-level between the plateau inside and the background outside, both
    measured on that profile, so a lighting gradient across the target does not shift it.
    A blob fails when too few profiles show a clean edge (occluded, cut by the image border),
    when the edge points are not a circle on the horizontal plane nor on a tilted plate
    (residual), or when the circle's radius is not the target's. Any number of blobs (a busy
    frame of hundreds is one batch too). ``keep_edges`` keeps the edge points (full-image px and
    on the plane) and the rim points (``TargetFit.rim_plane``: each profile's centroid of the
    fall, :data:`_RIM_WINDOW_PX`), and measures each level fit's rim on them (``TargetFit.rim``,
    for the heights).
    """
    return [a.fit for a in _refine(grey, offset, blobs, finder, keep_edges)]


@dataclass(frozen=True)
class _Assessed:
    fit: TargetFit | None
    reason: str
    radius_mm: float
    residual_mm: float
    tilt_deg: float


def _refine(
    grey: np.ndarray, offset: tuple[int, int], blobs: list[Blob], finder: Finder,
    keep_edges: bool = False,
) -> list[_Assessed]:
    """:func:`refine_targets` with the reason and the fit's figures for every blob."""
    if not blobs:
        return []
    mapper, geometry = finder.mapper, finder.geometry
    p = _N_PROFILES
    edge, ok, lv_in, lv_out, harm, rim_edge = _edges(grey, offset, blobs, finder, keep_edges)
    # profiles about a centre off the blob's (a predicted position) sample one side's plateau
    # too near its edge, which biases that side: redo those about the edge points' centre
    # (the first harmonic of the edge radii along the profiles is that offset)
    off = np.flatnonzero((np.abs(harm[:, 1]) > _RECENTRE_PX) & (harm[:, 3].real >= p // 2))
    if len(off):
        moved = [Blob(blobs[i].kind, dataclasses.replace(
            blobs[i].ellipse, u_px=blobs[i].ellipse.u_px + float(harm[i, 1].real),
            v_px=blobs[i].ellipse.v_px + float(harm[i, 1].imag)), blobs[i].expected_px,
            blobs[i].fill) for i in off]
        redone = _edges(grey, offset, moved, finder, keep_edges)
        edge[off], ok[off], lv_in[off], lv_out[off], harm[off] = redone[:5]
        if keep_edges:
            rim_edge[off] = redone[5]
    # the axis ratio of the sub-pixel edge, from the second harmonic a2 of the edge radii
    # r(phi) = R + a2 cos(2 (phi - phi0)): (R - a2) / (R + a2) (an ellipse near a circle)
    big_r, a2 = harm[:, 0].real, np.abs(harm[:, 2])
    ratio = (big_r - a2) / np.maximum(big_r + a2, 1e-9)
    if keep_edges:  # the heights' rim points too, in the same lookup
        both = mapper.to_plane_complex(np.concatenate([edge, rim_edge]))
        plane, rim_plane = both[:len(blobs)], both[len(blobs):]
    else:
        plane = mapper.to_plane_complex(edge)
    fits = _fit_circles(plane, ok)
    if keep_edges:  # the heights' rims, about the fits' centres (a tilted fit: not used)
        rim_at = _rims(rim_plane, ok, fits[:, 0] + 1j * fits[:, 1])
    has_edges = fits[:, 4] >= geometry.min_edge_fraction * p
    # fits on the horizontal plane that are ellipses: a tilted plate;
    # then every blob's cone is solved, so that a pair's plates can be matched (a tilted plate
    # that faces the camera looks level on the horizontal plane) (6.)
    tilted_blob = has_edges & (fits[:, 5] > TILT_F)  # an ellipse in the residuals, and the
    any_tilted = bool(tilted_blob.any())  # the rest of them small, of about a target's size:
    if any_tilted:  # a plate, no stone
        r_true = np.array([geometry.diameter_mm(b.kind) / 2 for b in blobs])
        tilted_blob &= ((fits[:, 6] <= geometry.max_residual_mm ** 2)
                        & (np.abs(fits[:, 2] / r_true - 1) <= 0.25))
        any_tilted = bool(tilted_blob.any())
    redo = np.flatnonzero(has_edges) if any_tilted else ()
    tilted = (_tilted_fits(plane[redo], ok[redo], mapper, geometry.max_tilt_deg)
              if len(redo) else [])
    tilt_row = {int(i): k for k, i in enumerate(redo)}
    out: list[_Assessed] = []
    good = np.flatnonzero(has_edges)
    centres = mapper.to_pixel(fits[good, :2]).tolist() if len(good) else []
    pix = dict(zip(good.tolist(), centres, strict=True))
    for i, blob in enumerate(blobs):
        xc, yc, r, resid, n_used = fits[i, :5].tolist()
        if i not in pix:
            out.append(_Assessed(None, "edge", r, resid, float("nan")))
            continue
        if ratio[i] < geometry.min_axis_ratio:
            out.append(_Assessed(None, "elongated", r, resid, float("nan")))
            continue
        extra: dict = {}
        centre_px = pix[i]
        if i in tilt_row:
            t = tilted[tilt_row[i]]
            extra = {"tilt_ambiguous": t.alternative is not None}
            if tilted_blob[i]:
                xc, yc, r, resid, n_used = t.x_mm, t.y_mm, t.radius_mm, t.residual_mm, t.n_used
                centre_px = mapper.to_pixel(np.array([[xc, yc]]))[0].tolist()
                extra.update(tilt_deg=t.tilt_deg, normal=t.normal)
            else:  # level: the plate its outline would be, for matching a pair's plates
                extra["cone_normal"] = t.normal
        tilt = extra.get("tilt_deg", 0.0)
        reason = _fit_reason(blob, r, resid, tilt, geometry)
        if reason:
            out.append(_Assessed(None, reason, r, resid, tilt))
            continue
        edges = edges_plane = rim = rim_pts = None
        if keep_edges:
            edges = edge[i][ok[i]].view(np.float64).reshape(-1, 2)  # (u, v) pairs
            edges_plane = plane[i][ok[i]]
            rim_pts = rim_plane[i][ok[i]]
            rim = None if tilt else (float(rim_at[i, 0].real), complex(rim_at[i, 1]))
        fit = TargetFit(
            blob.kind, (xc, yc, mapper.z_mm), tuple(centre_px), r, resid, int(n_used),
            float(lv_in[i]), float(lv_out[i]), blob.ellipse, edges, **extra,
            edge_plane=edges_plane, rim=rim, rim_plane=rim_pts,
        )
        if extra.get("tilt_ambiguous"):
            fit = _with_alternative(fit, tilted[tilt_row[i]], mapper)
        out.append(_Assessed(fit, "", r, resid, tilt))
    return out


def _fit_reason(blob: Blob, r: float, resid: float, tilt: float,
                geometry: TargetGeometry) -> str:
    """Why a circle fit is not the target's ("" if it is)."""
    if not resid <= geometry.max_residual_mm:
        return "residual"
    if not tilt <= geometry.max_tilt_deg:
        return "tilt"
    if not abs(r / (geometry.diameter_mm(blob.kind) / 2) - 1) <= geometry.radius_tolerance:
        return "radius"
    return ""


def _with_alternative(fit: TargetFit, tilted: _Tilted, mapper: PlaneMapper) -> TargetFit:
    """``fit`` with the other plate its outline allows as ``alternative``."""
    alt = tilted.alternative
    if alt is None:
        return fit
    centre_px = tuple(mapper.to_pixel(np.array([[alt.x_mm, alt.y_mm]]))[0].tolist())
    other = dataclasses.replace(
        fit, centre_mm=(alt.x_mm, alt.y_mm, mapper.z_mm), centre_px=centre_px,
        radius_mm=alt.radius_mm, residual_mm=alt.residual_mm, tilt_deg=alt.tilt_deg,
        normal=alt.normal, rim=None, cone_normal=None)
    return dataclasses.replace(fit, alternative=other)


def agree_tilt(large: TargetFit, small: TargetFit) -> tuple[TargetFit, TargetFit]:
    """The two targets of one robot with the plates that agree: both are on the robot's body,
    so they pitch and roll together; of each target's plates (itself and its ``alternative``,
    if ambiguous) the pair whose normals are nearest each other is taken (a mirrored plate is
    mirrored about its own line of sight, and the two lines differ). A fit accepted as level
    takes part with the plate its outline allows (``cone_normal``), not with its nominal
    vertical normal: a vertical is equally far from a target's two mirrored plates when the
    plates tilt a few degrees right under the camera, and would choose between them by chance
    (the level fit is returned as it is). Unambiguous fits are returned as they are."""
    if large.alternative is None and small.alternative is None:
        return large, small
    options = [(a, b) for a in (large, large.alternative) if a is not None
               for b in (small, small.alternative) if b is not None]
    best = max(options, key=lambda ab: float(np.dot(_plate_normal(ab[0]),
                                                    _plate_normal(ab[1]))))
    return best


def _plate_normal(fit: TargetFit) -> tuple[float, float, float]:
    """The normal a fit's plate is matched on (:func:`agree_tilt`)."""
    return fit.normal if fit.cone_normal is None else fit.cone_normal


def _edges(
    grey: np.ndarray, offset: tuple[int, int], blobs: list[Blob], finder: Finder,
    rims: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Sub-pixel edge points of every blob: (n, P) complex full-image px u + i v, the (n, P)
    mask of clean profiles, each blob's plateau and background grey levels (n,), (n, 4)
    complex: the edge's mean radius R (px), the first harmonic of its radii along the profiles
    (the rim centre's offset from the blob's, u + i v px), the second harmonic (half the axes'
    difference, px) and the count of clean profiles; and with ``rims`` the (n, P) rim points
    of the heights (full-image px, :data:`_RIM_WINDOW_PX`), else None."""
    geometry = finder.geometry
    n, m, p = len(blobs), len(_T), _N_PROFILES
    rows_e = [(b.ellipse.u_px - offset[0], b.ellipse.v_px - offset[1],
               0.25 * (b.ellipse.width_px + b.ellipse.height_px)) for b in blobs]
    e = np.array(rows_e)  # (n, 3): centre u, v in the region, mean radius (px)
    h, w = grey.shape
    # every profile's far end at least a pixel inside the region (per blob, in scalars)
    reach = [r + (_HALF_LEN_PX + 1) for _, _, r in rows_e]
    inside = np.array([u >= d and u + d < w - 1 and v >= d and v + d < h - 1
                       for (u, v, _), d in zip(rows_e, reach, strict=True)], dtype=bool)
    # sample coordinates (n, P, m) in the region's pixel frame (remap's fixed-point weights,
    # 1/32 px, average out over the profiles: < 0.002 px on a centre)
    radii = (e[:, 2:3] + _T)[:, None, :]  # (n, 1, m)
    # one two-channel map (u, v): the complex u + i v's parts side by side
    c_px = e[:, 0] + 1j * e[:, 1]  # the blobs' centres, u + i v px in the region
    uv = (c_px[:, None, None] + _CS[:, None] * radii).view(np.float64)
    uv = uv.astype(np.float32).reshape(n * p, m, 2)
    prof = cv2.remap(grey, uv, None, _INTERP, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.astype(np.float32).reshape(n, p, m)  # grey profiles, inside -> outside
    if finder.dark:
        prof = 255.0 - prof  # dark targets: edges of the inverted profiles
    inner = np.add.reduce(prof[..., :_END], axis=-1) * (1.0 / _END)
    outer = np.add.reduce(prof[..., -_END:], axis=-1) * (1.0 / _END)
    mid = 0.5 * (inner + outer)
    k = np.argmax(prof < mid[..., None], axis=-1)  # first sample darker than the mid-level
    rows = _ROWS[: n * p] if n <= _ROWS_CACHED else np.arange(n * p) * m
    kc = np.maximum(k, 1) + rows.reshape(n, p)  # k >= 1 to index its predecessor
    pf = prof.ravel()
    p_hi = pf[kc - 1]
    # p_hi >= mid > p_lo wherever the crossing is valid; the epsilon keeps the rest finite
    t_edge = (k - 1 + (p_hi - mid) / (p_hi - pf[kc] + 1e-6)) * _STEP_PX + _T[0]
    ok = (k >= 2) & (k <= m - 2) & (inner - outer >= geometry.min_contrast)
    ok &= inside[:, None]
    t_edge = np.where(ok, t_edge, 0.0)
    r_edge = t_edge + e[:, 2:3]  # (n, P)
    origin = (c_px + complex(offset[0], offset[1]))[:, None]
    edge = origin + _EXP * r_edge  # u + i v
    rim = None
    if rims:  # the centroid of the fall (inside -> outside) about the crossing
        # the weights (W - |t - t_edge|) / step within [0, 1], in samples, in float32
        w = np.abs(_T_MID_STEPS - (t_edge * (1.0 / _STEP_PX)).astype(np.float32)[..., None])
        np.subtract(_RIM_WINDOW_STEPS, w, out=w)
        np.minimum(np.maximum(w, 0.0, out=w), 1.0, out=w)
        w *= prof[..., :-1] - prof[..., 1:]
        t_rim = np.add.reduce(w * _T_MID, axis=-1) / (np.add.reduce(w, axis=-1) + 1e-9)
        rim = origin + _EXP * (np.where(ok, t_rim, 0.0) + e[:, 2:3])
    okf = ok.astype(np.float32)
    n_ok = np.add.reduce(okf, axis=1)
    cnt = np.maximum(n_ok, 1)
    lv_in = np.add.reduce(inner * okf, axis=1) / cnt
    lv_out = np.add.reduce(outer * okf, axis=1) / cnt
    if finder.dark:
        lv_in, lv_out = 255.0 - lv_in, 255.0 - lv_out
    # the edge radii's mean, first and second harmonics: r = R + Re(a1 e^-i phi) + ...
    mean_t = np.add.reduce(t_edge, axis=1) / cnt
    h = 2.0 * (t_edge @ _HARM - mean_t[:, None] * (okf @ _HARM)) / cnt[:, None]
    harm = np.empty((n, 4), dtype=np.complex128)
    harm[:, 0] = np.where(n_ok > 0, e[:, 2] + mean_t, 0.0)
    harm[:, 1:3] = h
    harm[:, 3] = n_ok
    return edge, ok, lv_in, lv_out, harm, rim


def _fit_circles(z: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Batched algebraic (Kasa) circle fits of (n, P) points z = x + i y where ``ok`` (n, P).

    Returns (n, 7): x centre, y centre, radius, RMS radial residual, points used (in z's
    units), the F statistic of an ellipse in the residuals and the residual variance without
    it.
    With q = z - mean, the Kasa normal equations for the centre c read
    A c + B conj(c) = b with A = sum |q|^2, B = sum q^2, b = sum q |q|^2, so
    c = (A b - B conj(b)) / (A^2 - |B|^2), and r^2 = mean |q|^2 + |c|^2. A fit with points
    beyond 4 sigma (a stone's edge, a glint) is redone once without them. The Kasa fit is
    unbiased to first order on a whole circle, which is what a target gives. A tilted plate's
    edge on the horizontal plane is an ellipse: radial residuals a2 cos(2 (phi - phi0));
    F = (K a2^2 / 4) / (residual variance without it), with K points, is about 1 for a circle
    and grows with the tilt's share of the residual.
    """
    with np.errstate(divide="ignore", invalid="ignore"):  # NaN where there are no points
        return _kasa_fits(z, ok)


def _kasa_fits(z: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """:func:`_fit_circles` itself."""
    wgt = ok.astype(np.float64)
    n_ok = np.maximum(np.add.reduce(wgt, axis=1), 1.0)  # every clean profile's point
    for attempt in range(2):
        cnt = n_ok if attempt == 0 else np.maximum(np.add.reduce(wgt, axis=1), 1.0)
        mu = np.add.reduce(wgt * z, axis=1) / cnt
        q = z - mu[:, None]
        qq = q.real * q.real + q.imag * q.imag
        wq = wgt * q
        a = np.add.reduce(wgt * qq, axis=1)
        bq = np.add.reduce(wq * q, axis=1)
        b = np.add.reduce(wq * qq, axis=1)
        c = (a * b - bq * b.conj()) / (a * a - (bq * bq.conj()).real)
        r = np.sqrt(a / cnt + (c * c.conj()).real)
        qc = q - c[:, None]  # the points about the centre
        rho = np.abs(qc)
        d = rho - r[:, None]
        d2 = d * d
        var = np.add.reduce(wgt * d2, axis=1) / cnt
        if attempt == 1:
            break
        outlier = (d2 > 16.0 * var[:, None]) & ok
        if not outlier.any():
            break
        wgt = np.where(outlier, 0.0, wgt)
    centre = mu + c
    # second harmonic of the residuals along the profiles (the plane is the image turned,
    # perhaps mirrored, and barely sheared: the amplitude is the same in either's angles)
    h2 = 2.0 * (wgt * d @ _EXP2_CONJ) / cnt
    rest = np.maximum(var - 0.5 * (h2.real * h2.real + h2.imag * h2.imag), 1e-12)
    f_stat = (0.5 * cnt) * (var - rest) / rest  # NaN (no points) is no ellipse either
    cols = [centre.real, centre.imag, r, np.sqrt(var), np.add.reduce(wgt, axis=1), f_stat, rest]
    return np.array(cols).T


def _rims(z: np.ndarray, ok: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Each row's rim about ``centre`` (n,) complex, as
    :func:`~dozervision.tracking.target_height.measure_rims` measures a level rim (``weighted``
    False) from the ``ok`` points of (n, P) ``z``: (n, 2) complex, the mean distance a0 of the
    points from the centre and the second harmonic 2 mean((rho - a0) e^{2i theta}) of those
    distances (theta the points' angle about the centre). A level fit's rim is a circle on
    the plane, whose mean radius the profiles' uneven spacing there does not bias (weighting
    them by their angle changed no figure of the climb)."""
    okf = ok.astype(np.float64)
    n_ok = np.maximum(np.add.reduce(okf, axis=1), 1.0)
    q = z - centre[:, None]
    rho = np.abs(q)
    u = q / np.where(ok, rho, 1.0)  # e^{i theta} (a point off the rim may be anywhere)
    a0 = np.add.reduce(okf * rho, axis=1) / n_ok
    h = np.add.reduce(okf * (rho - a0[:, None]) * (u * u), axis=1) * (2.0 / n_ok)
    return np.stack([a0 + 0j, h], axis=1)


#: the F statistic above which the edge points on the horizontal plane are an ellipse (a
#: tilted plate) rather than a noisy circle (white noise: P(F > 10) ~ 0.03 % with 48 points;
#: F > 6 in 10 % of the synthetic path's frames, whose rim residuals are not white)
TILT_F = 10.0


@dataclass(frozen=True)
class _Tilted:
    """One circle on a tilted plate: centre X, Y on Z = h (mm), radius and RMS residual on the
    plate (mm), points used, tilt from the horizontal (deg), upward unit normal (world);
    ``alternative`` the other plate of the cone when it is plausible too (its own _Tilted)."""

    x_mm: float
    y_mm: float
    radius_mm: float
    residual_mm: float
    n_used: float
    tilt_deg: float
    normal: tuple[float, float, float]
    alternative: _Tilted | None = None


def _tilted_fits(plane: np.ndarray, ok: np.ndarray, mapper: PlaneMapper,
                 max_tilt_deg: float = 40.0) -> list[_Tilted]:
    """Circles on tilted plates through their centre, from (n, P) edge points ``plane``
    (world X + i Y on the mapper's plane Z = h, mm) where ``ok``.

    The edge rays d from the camera centre O form an elliptic cone d^T Q d = 0. For a circle
    of radius r, centre C and unit normal n (away from the camera; h = n . (C - O)),
    Q ~ h^2 I + (|m|^2 - r^2 - h^2) n n^T - h (m n^T + n m^T) with m = C - O - h n. Scaled so
    that its middle eigenvalue is 1, its eigenvalues are l1 >= 1 > 0 > l3; with unit
    eigenvectors u1, u3 (u3 into the scene), s1 = sqrt((l1 - 1) / (l1 - l3)) and
    s3 = sqrt((1 - l3) / (l1 - l3)): n = +-s1 u1 + s3 u3, C - O ~ +-l3 s1 u1 + l1 s3 u3 and
    r = h sqrt(-l1 l3). The two signs are the two plates a circle's outline allows; the more
    level one is taken. The true centre is where its ray meets Z = h (the plate tilts about
    its centre), exact for any tilt; the residual is that of the edge rays met with the
    plate's plane. Q is fitted (conic, a + c = 1) in a frame along the cone's mean ray, and
    refitted once without points beyond 4 sigma.
    """
    o = np.asarray(mapper._origin, dtype=np.float64)
    n = plane.shape[0]
    d = np.stack([plane.real - o[0], plane.imag - o[1],
                  np.full(plane.shape, mapper.z_mm - o[2])], axis=-1)  # (n, P, 3) rays
    w = ok.astype(np.float64)
    axis = np.einsum("np,npi->ni", w, d / np.linalg.norm(d, axis=-1, keepdims=True))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    ref = np.where(np.abs(axis[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(ref, axis)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    frame = np.stack([e1, np.cross(axis, e1), axis], axis=1)  # (n, 3, 3), rows e1 e2 e3
    c = np.einsum("nij,npj->npi", frame, d)
    x, y = c[..., 0] / c[..., 2], c[..., 1] / c[..., 2]
    for attempt in range(2):
        sols = _cone_pose(_cone(x, y, w), frame, o, mapper.z_mm)
        dist = _plate_distances(d, o, *sols[0][:3])
        cnt = np.maximum(w.sum(axis=1), 1.0)
        var = (w * dist * dist).sum(axis=1) / cnt
        if attempt == 1:
            break
        outlier = (dist * dist > 16.0 * var[:, None]) & (w > 0)
        if not outlier.any():
            break
        w = np.where(outlier, 0.0, w)
    alt_var = (w * _plate_distances(d, o, *sols[1][:3]) ** 2).sum(axis=1) / cnt
    fx = float(mapper.camera.fx)
    out = []
    for i in range(n):
        made = [_Tilted(float(centre[i, 0]), float(centre[i, 1]), float(radius[i]),
                        float(np.sqrt(v[i])), float(w[i].sum()), float(tilt[i]),
                        tuple(float(x) for x in nrm[i] * np.sign(nrm[i, 2])))
                for (centre, nrm, radius, tilt, ray), v in zip(sols, (var, alt_var), strict=True)]
        sep_px = fx * float(np.arccos(min(float(sols[0][4][i] @ sols[1][4][i]), 1.0)))
        if made[1].tilt_deg <= max_tilt_deg and sep_px > 0.01:
            made[0] = dataclasses.replace(made[0], alternative=made[1])
        out.append(made[0])
    return out


def _plate_distances(d: np.ndarray, o: np.ndarray, centre: np.ndarray, nrm: np.ndarray,
                     radius: np.ndarray) -> np.ndarray:
    """(n, P) signed distances (mm) from the circles of the edge rays ``d`` met with the
    plates' planes; a ray that misses is 1e9 away."""
    with np.errstate(divide="ignore", invalid="ignore"):
        hd = np.einsum("ni,ni->n", nrm, centre - o)
        t = hd[:, None] / np.einsum("npi,ni->np", d, nrm)
        pts = o + t[..., None] * d
        dist = np.linalg.norm(pts - centre[:, None, :], axis=-1) - radius[:, None]
    return np.where(np.isfinite(dist), dist, 1e9)


def _cone(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n, 3, 3) conics of weighted (n, P) points (x, y) (the cone matrices in (x, y, 1))."""
    cnt = np.maximum(w.sum(axis=1), 1.0)
    mx, my = (w * x).sum(axis=1) / cnt, (w * y).sum(axis=1) / cnt
    s = np.sqrt((w * ((x - mx[:, None]) ** 2 + (y - my[:, None]) ** 2)).sum(axis=1) / cnt)
    xs, ys = (x - mx[:, None]) / s[:, None], (y - my[:, None]) / s[:, None]
    # a x^2 + b x y + (1 - a) y^2 + d x + e y + f = 0 in the scaled coordinates
    a_mat = np.stack([xs * xs - ys * ys, xs * ys, xs, ys, np.ones_like(xs)], axis=-1)
    normal = np.einsum("np,npi,npj->nij", w, a_mat, a_mat)
    rhs = np.einsum("np,npi,np->ni", w, a_mat, -ys * ys)
    a, b, dd, e, f = np.linalg.solve(normal, rhs[..., None])[..., 0].T
    m = np.empty((len(a), 3, 3))
    m[:, 0, 0], m[:, 1, 1], m[:, 2, 2] = a, 1.0 - a, f
    m[:, 0, 1] = m[:, 1, 0] = 0.5 * b
    m[:, 0, 2] = m[:, 2, 0] = 0.5 * dd
    m[:, 1, 2] = m[:, 2, 1] = 0.5 * e
    tr = np.zeros((len(a), 3, 3))  # (xs, ys, 1) = tr (x, y, 1)
    tr[:, 0, 0] = tr[:, 1, 1] = 1.0 / s
    tr[:, 0, 2], tr[:, 1, 2], tr[:, 2, 2] = -mx / s, -my / s, 1.0
    return np.einsum("nji,njk,nkl->nil", tr, m, tr)


def _cone_pose(q: np.ndarray, frame: np.ndarray, o: np.ndarray, z_mm: float) -> list[tuple]:
    """The two plates of each cone ``q`` (n, 3, 3, in the blob's ``frame``), the more level
    first: each (centre on Z = ``z_mm`` (n, 3) world mm, unit normal away from the camera
    (n, 3), radius (n,) mm, tilt (n,) deg, the centre's unit ray (n, 3)). NaN where the cone
    is not an ellipse's."""
    lam, vec = np.linalg.eigh(q)
    flip = (lam > 0).sum(axis=1) != 2
    if flip.any():
        lam[flip], vec[flip] = -lam[flip][:, ::-1], vec[flip][:, :, ::-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        l1, l3 = lam[:, 2] / lam[:, 1], lam[:, 0] / lam[:, 1]
        s1 = np.sqrt(np.maximum(l1 - 1.0, 0.0) / (l1 - l3))
        s3 = np.sqrt((1.0 - l3) / (l1 - l3))
        rho = np.sqrt(-l1 * l3)
    u1, u3 = vec[:, :, 2], vec[:, :, 0] * np.sign(vec[:, 2:3, 0])
    sols = []
    for sg in (1.0, -1.0):
        nrm = np.einsum("nji,nj->ni", frame, sg * s1[:, None] * u1 + s3[:, None] * u3)
        ray = np.einsum("nji,nj->ni", frame, (sg * l3 * s1)[:, None] * u1
                        + (l1 * s3)[:, None] * u3)
        ray /= np.linalg.norm(ray, axis=1, keepdims=True)
        tilt = np.degrees(np.arccos(np.minimum(np.abs(nrm[:, 2]), 1.0)))
        with np.errstate(divide="ignore", invalid="ignore"):
            centre = o + ((z_mm - o[2]) / ray[:, 2])[:, None] * ray
            radius = np.einsum("ni,ni->n", nrm, centre - o) * rho
        sols.append([centre, nrm, radius, tilt, ray])
    swap = sols[1][3] < sols[0][3]  # the more level plate first
    first = [np.where(swap[(...,) + (None,) * (a.ndim - 1)], b, a)
             for a, b in zip(sols[0], sols[1], strict=True)]
    second = [np.where(swap[(...,) + (None,) * (a.ndim - 1)], a, b)
              for a, b in zip(sols[0], sols[1], strict=True)]
    return [tuple(first), tuple(second)]


def survey(
    grey: np.ndarray, offset: tuple[int, int], finder: Finder, fixed_level: float | None = None
) -> list[Candidate]:
    """Every candidate a search of ``grey`` (``offset`` its top-left in the frame) looks at,
    with why it is not a target: the blobs of :func:`find_blobs` with their circle fits
    ("" for a target), then those the shape checks turned down. Contours too short or too long
    for any target's outline (specks of texture, a whole bright sheet) are not candidates."""
    rejected: list[Candidate] = []
    blobs = find_blobs(grey, offset, finder, fixed_level, rejected)
    out: list[Candidate] = []
    for b, a in zip(blobs, _refine(grey, offset, blobs, finder), strict=True):
        e = b.ellipse
        out.append(Candidate(b.kind, e, e.minor_px / e.major_px, b.fill,
                             b.expected_px, a.reason, a.radius_mm, a.residual_mm, a.tilt_deg))
    seen = [(c.ellipse.u_px, c.ellipse.v_px) for c in out]
    for c in rejected:  # windows around nearby coarse blobs overlap: each contour once
        if any(abs(c.ellipse.u_px - u) + abs(c.ellipse.v_px - v) <= 2.0 for u, v in seen):
            continue
        seen.append((c.ellipse.u_px, c.ellipse.v_px))
        out.append(c)
    return out
