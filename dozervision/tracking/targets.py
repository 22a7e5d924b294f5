"""Finding and measuring the robot's two circular targets in a tracking-camera image (A.2.2).

The pipeline, per image region:

1. **Segment** bright blobs: a grey level between target and local background. In the tracking
   ROI the level is the mid-level measured on the previous frame's targets (as WhyCon does); in
   a full-frame search it comes from a coarse map of local peak and local mean
   (:func:`local_level`); a fixed level from the rig config overrides both.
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

Everything here is a pure function of its inputs. Pixel coordinates are full-image (u right,
v down, pixel centres at integers); world coordinates are the rig's (mm, Z up).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dozervision.camera.model import CameraModel

__all__ = [
    "Blob",
    "Ellipse",
    "Finder",
    "PlaneMapper",
    "TargetFit",
    "TargetGeometry",
    "detect_blobs",
    "find_blobs",
    "halve",
    "local_level",
    "refine_targets",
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


@dataclass(frozen=True)
class TargetGeometry:
    """What a target must look like: diameters and height in mm, and the tolerances.

    ``size_tolerance`` bounds the blob's axes against the expected image diameter (relative);
    ``radius_tolerance`` bounds the refined circle's radius against the true one (relative; it
    also absorbs the target height changing by ``height_variation_mm``).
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

    def diameter_mm(self, kind: str) -> float:
        return self.large_diameter_mm if kind == "large" else self.small_diameter_mm


class PlaneMapper:
    """Distorted pixels -> world points on a horizontal plane Z = z_mm, fast (tens of points).

    The exact ray-plane intersection of :meth:`CameraModel.pixel_to_world`, tabulated once on a
    grid every :data:`TABLE_STEP_PX` px over the image and interpolated bilinearly: the map is
    smooth, so the table is within 5e-4 px of the exact mapping everywhere on the reference
    camera (a test checks 1e-3 px), and a lookup costs a few microseconds instead of an
    iterative undistortion per point. Also holds a coarse map of the plane's resolution (mm/px).
    """

    TABLE_STEP_PX = 2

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
        tu = np.arange(-s, w + 2 * s, s, dtype=np.float64)
        tv = np.arange(-s, h + 2 * s, s, dtype=np.float64)
        uu, vv = np.meshgrid(tu, tv)
        table = self._exact(np.stack([uu.ravel(), vv.ravel()], axis=-1), self.z_mm)
        self._table_c = table[:, 0] + 1j * table[:, 1]  # X + i Y, row-major over (v, u)
        self._table_shape = (len(tv), len(tu))
        self.grid_step_px = grid_step_px
        gu = np.arange(0, w + grid_step_px, grid_step_px, dtype=np.float64)
        gv = np.arange(0, h + grid_step_px, grid_step_px, dtype=np.float64)
        uu, vv = np.meshgrid(gu, gv)
        grid = np.stack([uu, vv], axis=-1)
        self.mm_per_px = camera.floor_resolution_mm_per_px(grid, z_mm)  # (len(gv), len(gu))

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
        au, av = fu - iu, fv - iv
        i = iv * cols + iu
        t = self._table_c
        a = t[i]
        top = a + (t[i + 1] - a) * au
        b = t[i + cols]
        return top + (b + (t[i + cols + 1] - b) * au - top) * av

    def to_pixel(self, xy_mm: np.ndarray, z_mm: float | None = None) -> np.ndarray:
        """(N, 2) world X, Y on the plane -> (N, 2) distorted pixels."""
        xy = np.asarray(xy_mm, dtype=np.float64).reshape(-1, 2)
        z = self.z_mm if z_mm is None else float(z_mm)
        pts = np.column_stack([xy, np.full(len(xy), z)])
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
    grey: np.ndarray, tile_px: int, min_contrast: float = 40.0, relative_contrast: float = 0.0
) -> np.ndarray:
    """Per-pixel grey level half-way between the local peak and the local mean.

    The image is cut into ``tile_px`` tiles; each tile's peak is the maximum over it and its
    8 neighbours (so a target on a tile border sees one consistent level), its background the
    mean over the same 3x3 tiles. The level is their mean (the WhyCon mid-level), and copes
    with a lighting gradient across the frame that defeats any single global level. Tiles
    whose contrast (peak - mean) is below ``min_contrast`` grey levels, or below
    ``relative_contrast`` times the largest contrast in the image, get level 255 (nothing is
    brighter): the floor's texture is never as contrasted as a target on its dark plate, so in
    a frame that shows a target the floor yields no blobs. Interpolated bilinearly between
    tiles; float32 of grey's shape.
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
    floor = max(min_contrast, relative_contrast * float(contrast.max()))
    level = np.where(contrast >= floor, 0.5 * (peak + mean), 255.0).astype(np.float32)
    full = cv2.resize(level, (tw * tile_px, th * tile_px), interpolation=cv2.INTER_NEAREST)
    return full[:h, :w]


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


def find_blobs(
    grey: np.ndarray, offset: tuple[int, int], finder: Finder, fixed_level: float | None = None
) -> list[Blob]:
    """Target candidates in ``grey`` (the search region; ``offset`` its top-left in the frame).

    Coarse to fine: on the region shrunk so the small target is ~4-8 px across, bright blobs
    of a plausible size are found with :func:`local_level` (the stones' texture averages out
    there, so the floor yields few contours); around each, the full-resolution window is
    thresholded at the local level found there and checked by :func:`detect_blobs`.
    ``fixed_level`` (the rig config's fixed threshold) replaces the local levels.
    """
    f = 1 << finder.halvings
    small = halve(grey, finder.halvings)
    d_lo = finder.d_min_px / f  # coarse px
    d_hi = finder.d_max_px / f
    if fixed_level is None:
        level = local_level(small, max(4, int(round(2 * d_hi))), relative_contrast=0.4)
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
        for b in detect_blobs(grey[y0:y1, x0:x1], (offset[0] + x0, offset[1] + y0), finder, lv):
            if all(abs(b.ellipse.u_px - o.ellipse.u_px) + abs(b.ellipse.v_px - o.ellipse.v_px)
                   > 2.0 for o in blobs):
                blobs.append(b)
    return blobs


def detect_blobs(
    grey: np.ndarray, offset: tuple[int, int], finder: Finder, level: float
) -> list[Blob]:
    """Bright, filled, elliptical blobs of a target's size in ``grey`` thresholded at ``level``.

    ``offset`` is the region's top-left corner (u0, v0) in the full image. Returns candidates
    classified "large" / "small" by their size against the size each target must have at that
    place in the image; blobs with a hole, too elongated, not filling their ellipse, or of
    neither size are dropped.
    """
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
        child = hier[i, 2]
        holed = False
        while child != -1:
            if cv2.contourArea(contours[child]) > 0.02 * area:
                holed = True
                break
            child = hier[child, 0]
        if holed:
            continue  # a ring is not a target, however round
        (cu, cv_), (ew, eh), ang = cv2.fitEllipseDirect(c)
        major, minor = max(ew, eh), min(ew, eh)
        if minor <= 0 or minor / major < geometry.min_axis_ratio:
            continue
        u, v = cu + u0, cv_ + v0
        mm_px = mapper.resolution_mm_per_px(u, v)
        # the fitted ellipse passes through pixel centres of the boundary: half a px inside
        fill = area / (np.pi / 4 * (ew + 1) * (eh + 1))
        if not geometry.fill_range[0] <= fill <= geometry.fill_range[1]:
            continue
        size = 0.5 * (major + minor) + 1.0
        for kind in ("large", "small"):
            expected = geometry.diameter_mm(kind) / mm_px
            if abs(size / expected - 1.0) <= geometry.size_tolerance:
                blobs.append(Blob(kind, Ellipse(u, v, ew + 1, eh + 1, ang), expected, fill))
                break
    return blobs


# --- 4.-5. sub-pixel edge and true centre --------------------------------------------------------
_N_PROFILES = 48
_HALF_LEN_PX = 3.0
_STEP_PX = 0.25
_T = np.arange(-_HALF_LEN_PX, _HALF_LEN_PX + 1e-9, _STEP_PX)
_PHI = np.linspace(0.0, 2 * np.pi, _N_PROFILES, endpoint=False)
_COS, _SIN = np.cos(_PHI), np.sin(_PHI)
_EXP = np.exp(1j * _PHI)  # radial directions as complex numbers
_END = 3  # samples averaged at each end of a profile for the plateau and background levels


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
    when the edge points on the target plane are not a circle (residual), or when the circle's
    radius is not the target's. ``keep_edges`` keeps the edge points (full-image px) on each fit.
    """
    if not blobs:
        return []
    mapper, geometry = finder.mapper, finder.geometry
    n, m, p = len(blobs), len(_T), _N_PROFILES
    e = np.array([[b.ellipse.u_px - offset[0], b.ellipse.v_px - offset[1],
                   0.25 * (b.ellipse.width_px + b.ellipse.height_px)] for b in blobs])
    h, w = grey.shape
    reach = e[:, 2] + (_HALF_LEN_PX + 1)
    inside = ((e[:, 0] >= reach) & (e[:, 0] + reach < w - 1)
              & (e[:, 1] >= reach) & (e[:, 1] + reach < h - 1))
    # sample coordinates (n, P, m) in the region's pixel frame (remap's fixed-point weights,
    # 1/32 px, average out over the profiles: < 0.002 px on a centre)
    radii = (e[:, 2:3] + _T)[:, None, :]  # (n, 1, m)
    map_u = (e[:, 0, None, None] + _COS[:, None] * radii).astype(np.float32).reshape(n * p, m)
    map_v = (e[:, 1, None, None] + _SIN[:, None] * radii).astype(np.float32).reshape(n * p, m)
    prof = cv2.remap(grey, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    prof = prof.astype(np.float32).reshape(n, p, m)  # grey profiles, inside -> outside
    inner = np.add.reduce(prof[..., :_END], axis=-1) * (1.0 / _END)
    outer = np.add.reduce(prof[..., -_END:], axis=-1) * (1.0 / _END)
    mid = 0.5 * (inner + outer)
    k = np.argmax(prof < mid[..., None], axis=-1)  # first sample darker than the mid-level
    kc = (k + (k == 0)) + _ROWS[: n * p].reshape(n, p)  # k >= 1 to index its predecessor
    pf = prof.ravel()
    p_hi = pf[kc - 1]
    # p_hi >= mid > p_lo wherever the crossing is valid; the epsilon keeps the rest finite
    t_edge = (k - 1 + (p_hi - mid) / (p_hi - pf[kc] + 1e-6)) * _STEP_PX + _T[0]
    ok = (k >= 2) & (k <= m - 2) & (inner - outer >= geometry.min_contrast)
    ok &= inside[:, None]
    r_edge = np.where(ok, t_edge, 0.0) + e[:, 2:3]  # (n, P)
    edge = (e[:, 0:1] + offset[0] + 1j * (e[:, 1:2] + offset[1])) + _EXP * r_edge  # u + i v
    fits = _fit_circles(mapper.to_plane_complex(edge), ok)
    okf = ok.astype(np.float32)
    cnt = np.maximum(okf.sum(axis=1), 1)
    lv_in, lv_out = (inner * okf).sum(axis=1) / cnt, (outer * okf).sum(axis=1) / cnt
    out: list[TargetFit | None] = []
    min_edges = geometry.min_edge_fraction * p
    good = [i for i in range(n) if fits[i, 4] >= min_edges]
    centres = mapper.to_pixel(fits[good, :2]).tolist() if good else []
    pix = dict(zip(good, centres, strict=True))
    for i, blob in enumerate(blobs):
        xc, yc, r, resid, n_used = fits[i].tolist()
        r_true = geometry.diameter_mm(blob.kind) / 2
        if (i not in pix or not abs(r / r_true - 1) <= geometry.radius_tolerance
                or not resid <= geometry.max_residual_mm):
            out.append(None)
            continue
        edges = None
        if keep_edges:
            pts = edge[i][ok[i]]
            edges = np.stack([pts.real, pts.imag], axis=-1)
        out.append(TargetFit(
            blob.kind, (xc, yc, mapper.z_mm), tuple(pix[i]), r, resid, int(n_used),
            float(lv_in[i]), float(lv_out[i]), blob.ellipse, edges,
        ))
    return out


_ROWS = np.arange(64 * _N_PROFILES) * len(_T)  # flat offset of each profile's first sample


def _fit_circles(z: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Batched algebraic (Kasa) circle fits of (n, P) points z = x + i y where ``ok`` (n, P).

    Returns (n, 5): x centre, y centre, radius, RMS radial residual, points used (in z's
    units). With q = z - mean, the Kasa normal equations for the centre c read
    A c + B conj(c) = b with A = sum |q|^2, B = sum q^2, b = sum q |q|^2, so
    c = (A b - B conj(b)) / (A^2 - |B|^2), and r^2 = mean |q|^2 + |c|^2. A fit with points
    beyond 4 sigma (a stone's edge, a glint) is redone once without them. The Kasa fit is
    unbiased to first order on a whole circle, which is what a target gives.
    """
    wgt = ok.astype(np.float64)
    for attempt in range(2):
        cnt = np.maximum(wgt.sum(axis=1), 1.0)
        mu = (wgt * z).sum(axis=1) / cnt
        q = z - mu[:, None]
        qq = q.real * q.real + q.imag * q.imag
        wq = wgt * q
        a = (wgt * qq).sum(axis=1)
        bq = (wq * q).sum(axis=1)
        b = (wq * qq).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            c = (a * b - bq * b.conj()) / (a * a - (bq * bq.conj()).real)
            r = np.sqrt(a / cnt + (c * c.conj()).real)
        d2 = (np.abs(q - c[:, None]) - r[:, None]) ** 2
        var = (wgt * d2).sum(axis=1) / cnt
        if attempt == 1:
            break
        outlier = (d2 > 16.0 * var[:, None]) & ok
        if not outlier.any():
            break
        wgt = np.where(outlier, 0.0, wgt)
    centre = mu + c
    return np.stack([centre.real, centre.imag, r, np.sqrt(var), wgt.sum(axis=1)], axis=-1)
