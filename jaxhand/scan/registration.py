"""The paper's processing of two range scans (§3.1): platform removal, marker finding and
matching, the least-squares rigid motion between the marker sets, and the merged cloud.

All NumPy (data preparation, not part of the differentiable model); every stage raises a
`ValueError` with a clear message on data that cannot support it (NaN points, a scan that is all
platform, too few or collinear markers, marker counts that differ).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import numpy as np
from jaxtyping import Bool, Float, Int

from .._numbers import is_real_number
from .range_scan import RangeScan

__all__ = ["RigidTransform", "MergedScan", "remove_platform", "find_markers", "match_markers", "rigid_align", "merge_scans"]


class RigidTransform(eqx.Module):
    """A rigid motion `y = rotation @ x + translation` and the RMS residual of its fit.

    **Fields:** `rotation` (3, 3) proper rotation (det = +1), `translation` (3,) [m],
    `rms` float, root-mean-square distance between the moved source points and the target [m].
    """

    rotation: Float[np.ndarray, "3 3"]
    translation: Float[np.ndarray, "3"]
    rms: float

    @property
    def matrix(self) -> Float[np.ndarray, "4 4"]:
        """The 4x4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def apply(self, points: Float[np.ndarray, "*n 3"]) -> Float[np.ndarray, "*n 3"]:
        """Move points (or, with zero translation, directions) by this transform."""
        return np.asarray(points) @ self.rotation.T + self.translation


class MergedScan(eqx.Module):
    """The whole hand as one cloud in the palm scan's frame (the paper's Fig. 3).

    **Fields:**

    - `points`: (N, 3) [m], the hand points of both scans, back points moved into the palm frame.
    - `normals`: (N, 3) unit outward normals (from the range grids, facing each scanner).
    - `side`: (N,) int8, 0 for points of the palm scan, 1 for the back scan.
    - `back_to_palm`: `RigidTransform` from the back frame to the palm frame (marker fit).
    - `report`: dict with marker counts, the matching, the RMS residual [m], point counts,
      and per-stage timings [s].
    """

    points: Float[np.ndarray, "N 3"]
    normals: Float[np.ndarray, "N 3"]
    side: Int[np.ndarray, " N"]
    back_to_palm: RigidTransform
    report: dict


# --------------------------------------------------------------------------------------------
# The simulator
# --------------------------------------------------------------------------------------------


def _is_finite_number(x) -> bool:
    return is_real_number(x) and bool(np.isfinite(x))


def _check_scan(scan, name="scan"):
    if not isinstance(scan, RangeScan):
        raise ValueError(f"`{name}` must be a RangeScan, got {type(scan).__name__}")
    bad = ~np.isfinite(scan.points[scan.mask]).all(axis=-1)
    if bad.any():
        raise ValueError(f"`{name}` has NaN or infinite points at {int(bad.sum())} valid pixels")
    if not np.isfinite(scan.intensity[scan.mask]).all():
        raise ValueError(f"`{name}` has NaN or infinite intensity at valid pixels")


def remove_platform(
    scan: RangeScan, threshold: float = 0.002, *, min_region: int = 64, name: str = "scan"
) -> Bool[np.ndarray, "H W"]:
    """The hand's pixels: valid returns higher than `threshold` [m] above the platform top.

    Connected regions (8-connectivity) of fewer than `min_region` pixels are dropped too: they
    are platform returns lifted over the threshold by range noise, not the replica.

    **Returns:** (H, W) bool mask of the hand (markers included).
    Raises `ValueError` when nothing is left (a scan that is all platform) or on NaN points.
    """
    from skimage.measure import label

    _check_scan(scan, name)
    if not _is_finite_number(threshold):
        raise ValueError(f"`threshold` must be a finite number [m], got {threshold!r}")
    hand = scan.mask & (scan.points[..., 2] > threshold)
    if min_region > 1 and hand.any():
        labels = np.asarray(label(hand, connectivity=2))  # an array already: skimage's signature also allows (labels, n)
        sizes = np.bincount(labels.ravel())
        big = sizes >= min_region
        big[0] = False
        hand = big[labels]
    if not hand.any():
        raise ValueError(
            f"`{name}` is all platform: no valid region higher than threshold={threshold} m"
        )
    return hand


def _fit_sphere(p, radius=None):
    """Least-squares sphere centre: the algebraic fit |p|^2 = 2 c.p + d, then, for a known
    `radius`, Gauss-Newton on sum (|p - c| - radius)^2 (much better conditioned on a cap)."""
    a = np.concatenate([2.0 * p, np.ones((len(p), 1))], axis=1)
    b = np.sum(p * p, axis=1)
    sol, *_ = np.linalg.lstsq(a, b, rcond=None)
    c = sol[:3]
    if radius is None:
        return c
    for _ in range(20):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        ok = dist > 0
        jac = -d[ok] / dist[ok, None]  # d(|p - c|)/dc
        res = dist[ok] - radius
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        c = c + step
        if np.linalg.norm(step) < 1e-12:
            break
    return c


def find_markers(
    scan: RangeScan,
    *,
    intensity_threshold: float = 0.8,
    min_pixels: int = 6,
    fit: Literal["sphere", "centroid"] = "sphere",
    marker_radius: float | None = 0.002,
    hand: Bool[np.ndarray, "H W"] | None = None,
    name: str = "scan",
) -> Float[np.ndarray, "M 3"]:
    """Marker positions in a scan's frame [m].

    Thresholds the intensity (bright, valid pixels), labels the connected regions
    (`skimage.measure.label`, 8-connectivity), drops regions under `min_pixels`, and gives for
    each region, in the order of `skimage.measure.regionprops` (by label, i.e. raster order),
    the least-squares sphere centre of its 3-D points (`fit="sphere"`: exact for the simulated
    spherical markers, whatever part of them is seen) or their 3-D centroid (`fit="centroid"`,
    the paper's, right for flat stickers). The sphere fit uses the known `marker_radius` [m]
    (the simulator's default, 2 mm); `None` fits the radius too (exact without noise, but far
    more sensitive to range noise on a small cap). `hand` (H, W), if given, limits the search.

    **Returns:** (M, 3) marker positions.
    """
    from skimage.measure import label, regionprops

    _check_scan(scan, name)
    if fit not in ("sphere", "centroid"):
        raise ValueError(f"`fit` must be 'sphere' or 'centroid', got {fit!r}")
    if not _is_finite_number(intensity_threshold):  # a NaN threshold found no marker at all
        raise ValueError(f"`intensity_threshold` must be a finite number, got {intensity_threshold!r}")
    if marker_radius is not None and not (_is_finite_number(marker_radius) and marker_radius > 0):
        raise ValueError(f"`marker_radius` must be a finite number > 0 [m] or None, got {marker_radius!r}")
    bright = scan.mask & (scan.intensity >= intensity_threshold)
    if hand is not None:
        hand = np.asarray(hand)
        if hand.shape != scan.shape or hand.dtype != bool:
            raise ValueError(f"`hand` must be a boolean mask of the scan's shape {scan.shape}, got {hand.dtype} {hand.shape}")
        bright &= hand
    labels = label(bright, connectivity=2)
    out = []
    for region in regionprops(labels):
        if region.area < min_pixels:
            continue
        rr, cc = region.coords[:, 0], region.coords[:, 1]
        pts = scan.points[rr, cc]
        if fit == "sphere" and len(pts) >= 8:
            out.append(_fit_sphere(pts, marker_radius))
        else:
            out.append(pts.mean(axis=0))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def _signature(p):
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return np.sort(d, axis=1)[:, 1:]


def match_markers(a: Float[np.ndarray, "M 3"], b: Float[np.ndarray, "M 3"]) -> Int[np.ndarray, " M"]:
    """Correspondence between two marker sets that differ by an unknown rigid motion.

    Each marker's signature is its sorted distances to the others (invariant under rigid
    motion); a first matching minimises the total signature difference (Hungarian algorithm),
    then the rigid fit of that matching moves `b` onto `a` and a second assignment by 3-D
    distance corrects any swap between markers of similar signature.

    **Returns:** `perm` (M,) int such that `a[i]` corresponds to `b[perm[i]]`.
    Raises `ValueError` when the counts differ or are under 3.
    """
    from scipy.optimize import linear_sum_assignment

    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if len(a) != len(b):
        raise ValueError(f"marker counts differ between scans: {len(a)} and {len(b)}")
    if len(a) < 3:
        raise ValueError(f"need at least 3 markers to match, got {len(a)}")
    sa, sb = _signature(a), _signature(b)
    cost = np.abs(sa[:, None, :] - sb[None, :, :]).sum(-1)
    rows, cols = linear_sum_assignment(cost)
    perm = np.empty(len(a), dtype=np.int64)
    perm[rows] = cols
    try:
        fit = rigid_align(b[perm], a)
    except ValueError:
        return perm
    moved = fit.apply(b)
    d = np.linalg.norm(a[:, None] - moved[None], axis=-1)
    rows, cols = linear_sum_assignment(d)
    perm2 = np.empty(len(a), dtype=np.int64)
    perm2[rows] = cols
    return perm2


def rigid_align(
    source: Float[np.ndarray, "N 3"], target: Float[np.ndarray, "N 3"], *, collinear_tol: float = 1e-3
) -> RigidTransform:
    """Least-squares rigid motion carrying `source` onto `target` (Kabsch / Umeyama, no scale).

    Minimises sum |R s_i + t - t_i|^2 over rotations R with det R = +1: the SVD of the
    cross-covariance gets its last singular direction flipped when needed, so a reflection is
    never returned (mirrored input gets the best proper rotation and a large residual).

    **Arguments:** `source`, `target` (N, 3) corresponding points [m], N >= 3, not collinear
    (the second singular value of the centred source must exceed `collinear_tol` times the
    first).

    **Returns:** `RigidTransform(rotation, translation, rms)`.
    """
    s = np.asarray(source, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != 3 or t.shape != s.shape:
        raise ValueError(f"`source` and `target` must both be (N, 3), got {s.shape} and {t.shape}")
    if len(s) < 3:
        raise ValueError(f"need at least 3 markers for a rigid alignment, got {len(s)}")
    if not (np.isfinite(s).all() and np.isfinite(t).all()):
        raise ValueError("marker positions contain NaN or infinite values")
    if not (_is_finite_number(collinear_tol) and 0 <= collinear_tol < 1):  # NaN passed every marker set
        raise ValueError(f"`collinear_tol` must be a number in [0, 1), got {collinear_tol!r}")
    cs, ct = s.mean(0), t.mean(0)
    s0, t0 = s - cs, t - ct
    for arr, nm in ((s0, "source"), (t0, "target")):
        sv = np.linalg.svd(arr, compute_uv=False)
        if sv[0] == 0 or sv[1] <= collinear_tol * sv[0]:
            raise ValueError(f"the {nm} markers are collinear (or coincide): a rigid motion is not determined")
    h = s0.T @ t0
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    d = 1.0 if d == 0 else d
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    trans = ct - rot @ cs
    res = s @ rot.T + trans - t
    rms = float(np.sqrt(np.mean(np.sum(res * res, axis=1))))
    return RigidTransform(rot, trans, rms)


def _grid_normals(points, valid):
    """Per-pixel unit normals from the range grid (central differences), facing up (+z)."""
    du = np.gradient(points, axis=1)
    dv = np.gradient(points, axis=0)
    n = np.cross(du, dv)
    n[n[..., 2] < 0] *= -1.0
    ln = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = ln[..., 0] > 0
    n = np.where(ok[..., None], n / np.where(ok, ln[..., 0], 1.0)[..., None], np.array([0.0, 0.0, 1.0]))
    return n


def _shifted(a, shift, axis):
    """`a` moved by `shift` (+-1) pixels along `axis`, NaN where it moved in from outside (not
    np.roll's wrap: a pixel on one edge has no neighbour on the other)."""
    out = np.full_like(a, np.nan)
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    src[axis], dst[axis] = (slice(None, -1), slice(1, None)) if shift > 0 else (slice(1, None), slice(None, -1))
    out[tuple(dst)] = a[tuple(src)]
    return out


def _hand_points(scan, threshold, intensity_threshold, min_region, name):
    """Hand points (markers excluded) and their normals; also the marker-free hand mask."""
    from scipy.ndimage import binary_dilation

    hand = remove_platform(scan, threshold, min_region=min_region, name=name)
    bright = scan.mask & (scan.intensity >= intensity_threshold)
    keep = hand & ~binary_dilation(bright, iterations=1)
    # Normals from neighbours that are themselves hand points: replace others by the pixel.
    pts = np.where(keep[..., None], scan.points, np.nan)
    filled = pts.copy()
    for axis in (0, 1):
        for shift in (1, -1):
            nb = _shifted(pts, shift, axis)
            hole = np.isnan(filled[..., 0]) & ~np.isnan(nb[..., 0])
            filled[hole] = nb[hole]
    filled = np.where(np.isnan(filled), 0.0, filled)
    # Central differences use both neighbours; where one is missing fall back to the pixel.
    grid = np.where(keep[..., None], scan.points, filled)
    normals = _grid_normals(grid, keep)
    return scan.points[keep], normals[keep], keep


def merge_scans(
    palm: RangeScan,
    back: RangeScan,
    *,
    threshold: float = 0.002,
    intensity_threshold: float = 0.8,
    min_pixels: int = 6,
    fit: Literal["sphere", "centroid"] = "sphere",
    marker_radius: float | None = 0.002,
    min_region: int = 64,
    collinear_tol: float = 1e-3,
) -> MergedScan:
    """Merge the palm and back scans into one cloud of the whole hand, in the palm frame.

    Removes the platform of each scan (`remove_platform`), finds the markers (`find_markers`),
    matches them (`match_markers`), fits the rigid motion back -> palm (`rigid_align`) and
    moves the back scan's hand points and normals by it. Marker pixels (and a one-pixel
    border) are left out of the cloud. Normals come from the range grid (central differences
    of neighbouring hand pixels), facing each scanner, then rotated with the back scan.

    **Arguments:**

    - `palm`, `back`: the two `RangeScan`s (their `scanner_from_object` is never read).
    - `threshold`: platform height threshold [m]; `min_region`: smallest hand region [pixels]
      (see `remove_platform`).
    - `intensity_threshold`, `min_pixels`, `fit`, `marker_radius`: see `find_markers`.
    - `collinear_tol`: see `rigid_align`.

    **Returns:** `MergedScan` (points, normals, side labels, the transform, a report).

    Raises `ValueError` with a clear message for: NaN points, a scan that is all platform,
    fewer than 3 markers found in a scan, marker counts that differ, collinear markers.
    """
    import time

    timings = {}
    t0 = time.perf_counter()
    p_pts, p_nrm, p_keep = _hand_points(palm, threshold, intensity_threshold, min_region, "palm")
    b_pts, b_nrm, b_keep = _hand_points(back, threshold, intensity_threshold, min_region, "back")
    timings["platform_removal"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    mk = dict(intensity_threshold=intensity_threshold, min_pixels=min_pixels, fit=fit, marker_radius=marker_radius)
    m_palm = find_markers(palm, **mk, name="palm")
    m_back = find_markers(back, **mk, name="back")
    timings["markers"] = time.perf_counter() - t0
    for m, nm in ((m_palm, "palm"), (m_back, "back")):
        if len(m) < 3:
            raise ValueError(f"found only {len(m)} markers in the {nm} scan; need at least 3")
    if len(m_palm) != len(m_back):
        raise ValueError(
            f"marker counts differ between scans: {len(m_palm)} in the palm scan, {len(m_back)} in the back scan"
        )

    t0 = time.perf_counter()
    perm = match_markers(m_palm, m_back)
    xf = rigid_align(m_back[perm], m_palm, collinear_tol=collinear_tol)
    timings["alignment"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    points = np.concatenate([p_pts, xf.apply(b_pts)], axis=0)
    normals = np.concatenate([p_nrm, b_nrm @ xf.rotation.T], axis=0)
    side = np.concatenate([np.zeros(len(p_pts), np.int8), np.ones(len(b_pts), np.int8)])
    timings["merge"] = time.perf_counter() - t0
    report = {
        "markers_palm": int(len(m_palm)),
        "markers_back": int(len(m_back)),
        "marker_match": perm.tolist(),
        "alignment_rms_m": xf.rms,
        "points_palm": int(len(p_pts)),
        "points_back": int(len(b_pts)),
        "points": int(len(points)),
        "timings_s": timings,
    }
    return MergedScan(points, normals, side, xf, report)
