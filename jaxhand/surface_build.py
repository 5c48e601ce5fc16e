"""Building the rest surface of the hand from a merged range cloud and the skeleton (§3.2).

Two methods turn the cloud of the whole hand (`jaxhand.scan.merge_scans`) into a triangle mesh
with skinning weights over the 20 joint frames:

- `method="implicit"` (the default, beyond the paper): a smoothed signed distance to the
  oriented cloud (Hoppe et al. 1992: the Gaussian-weighted mean of the signed distances to the
  tangent planes of the nearest points) sampled on a voxel grid, the sign far from the cloud
  taken from a flood fill from the grid's border, meshed with
  `skimage.measure.marching_cubes`; the largest component is kept, lightly smoothed (Taubin)
  and every vertex projected back onto the zero level of the fine field. The voxel size is
  chosen so the mesh lands near `target_triangles` (8000, the paper's budget). The result is a
  closed, consistently oriented 2-manifold (watertight).
- `method="paper"` (the paper's Fig. 4): `n_sections` section planes x = const along the
  hand's long axis; every point projected onto its nearest plane and assigned to the nearest
  link crossing that plane; per link and plane, polar coordinates around the link's crossing,
  `n_angles` new points evenly spaced from θmin to θmax (eq. 9), each radius interpolated
  linearly between the two original points nearest in angle (eq. 10); consecutive sections of
  the same finger (or of the palm) stitched into triangles, fingertips and the wrist end closed
  by a fan. The mesh is open where a section splits between links (the palm into the
  metacarpals, the finger crotches), so it is not watertight.

**The long axis** ("x" in the paper) is the direction from the wrist joint to the middle
fingertip of the skeleton at rest; in the frame of `jaxhand/data/right.glb` it is close to −y.

**Links.** Link j runs from joint j to its child (the fingertip for the last joint of a
finger); the wrist's link (the palm) runs from the wrist to the mean of the index, middle, ring
and little CMC joints. Skinning weights (both methods) come from the distances d_j of a vertex
to the 20 link segments: w_j ∝ exp(−(d_j − min_k d_k) / blend), the four largest kept and
normalised. A vertex deep in one link's territory is rigid with it (the paper's per-link
assignment); near a joint, where two links are about equally near, the weights blend smoothly
over a few millimetres, so bending neither tears nor creases the skin.

**Frames.** The cloud is moved into the skeleton's world frame by `transform` (4x4,
skeleton_from_cloud; the paper settled the skeleton into the data by hand). Everything returned
is in the skeleton's frame, in metres. All of this is NumPy/SciPy preprocessing: it runs once
to build a `jaxhand.surface.Surface`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from jaxtyping import Float, Int

from ._numbers import is_integer, is_real_number
from .skeleton import JOINT_NAMES, PARENTS, TIP_PARENTS, Skeleton, rest_frames_numpy

__all__ = [
    "SurfaceBuild",
    "build_surface",
    "surface_from_scans",
    "skeleton_links",
    "link_weights",
    "surface_error",
    "long_axis",
]


@dataclass(frozen=True)
class SurfaceBuild:
    """Result of `build_surface`.

    **Fields:**

    - `vertices`: (V, 3) float64 rest positions in the skeleton's frame [m].
    - `faces`: (F, 3) int32 triangles, counter-clockwise seen from outside.
    - `weights`: (V, 20) float64 skinning weights over the joint frames (rows sum to 1).
    - `report`: dict: `method`, `vertices`, `triangles`, `watertight`, `timings_s` per stage
      [s], and for the paper's method `sections` (per-plane link counts), `fill_ins` (list of
      `(link group, plane index)` filled from neighbours); for the implicit one `voxel_size`.
    """

    vertices: Float[np.ndarray, "V 3"]
    faces: Int[np.ndarray, "F 3"]
    weights: Float[np.ndarray, "V 20"]
    report: dict = field(default_factory=dict)

    def to_trimesh(self):
        """The mesh as a `trimesh.Trimesh` (no processing)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)


# --------------------------------------------------------------------------------------------
# Skeleton geometry
# --------------------------------------------------------------------------------------------


def _rest_geometry(skeleton: Skeleton):
    """Joint positions (20, 3) and tips (5, 3) at θ = 0, in NumPy (`rest_frames_numpy`)."""
    if not isinstance(skeleton, Skeleton):
        raise ValueError(f"`skeleton` must be a jaxhand Skeleton, got {type(skeleton).__name__}")
    _, positions, tips = rest_frames_numpy(skeleton)
    return positions, tips


def skeleton_links(skeleton: Skeleton) -> tuple[Float[np.ndarray, "20 3"], Float[np.ndarray, "20 3"]]:
    """The 20 link segments of the skeleton at rest (θ = 0), in its world frame [m].

    **Returns:** `(starts, ends)`, each (20, 3): link j runs from joint j to its child joint,
    to its fingertip for the last joint of a finger, and for the wrist (the palm) to the mean of
    the index, middle, ring and little CMC joints.
    """
    positions, tips = _rest_geometry(skeleton)
    return _links_from_positions(positions, tips)


def _links_from_positions(positions, tips):
    starts = positions.copy()
    ends = np.empty_like(positions)
    for j in range(len(JOINT_NAMES)):
        children = [k for k, p in enumerate(PARENTS) if p == j]
        if j in TIP_PARENTS:
            ends[j] = tips[TIP_PARENTS.index(j)]
        elif j == 0:
            palm = [k for k in children if not JOINT_NAMES[k].startswith("T")]
            ends[j] = positions[palm].mean(axis=0)
        else:
            ends[j] = positions[children[0]]
    return starts, ends


def long_axis(skeleton: Skeleton) -> Float[np.ndarray, "3"]:
    """Unit vector from the wrist to the middle fingertip at rest: the paper's "x" axis."""
    positions, tips = _rest_geometry(skeleton)
    return _long_axis(positions, tips)


def _long_axis(positions, tips):
    v = tips[2] - positions[0]
    return v / np.linalg.norm(v)


def _check_int(name, value, minimum):
    """`value` as an int >= `minimum`, or a ValueError naming the argument."""
    if not is_integer(value):
        raise ValueError(f"`{name}` must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"`{name}` must be >= {minimum}, got {value}")
    return int(value)


def _check_positive(name, value, unit=""):
    """`value` as a finite float > 0, or a ValueError naming the argument."""
    ok = is_real_number(value)
    if not (ok and np.isfinite(value) and value > 0):
        raise ValueError(f"`{name}` must be a finite number > 0{unit}, got {value!r}")
    return float(value)


def _segment_distances(points, starts, ends):
    """(N, L) distances from points to segments, and (N, L) parameters t in [0, 1]."""
    d = ends - starts  # (L, 3)
    dd = np.einsum("lk,lk->l", d, d)
    dd = np.where(dd > 0, dd, 1.0)
    rel = points[:, None, :] - starts[None]  # (N, L, 3)
    t = np.clip(np.einsum("nlk,lk->nl", rel, d) / dd, 0.0, 1.0)
    closest = starts[None] + t[..., None] * d[None]
    return np.linalg.norm(points[:, None, :] - closest, axis=-1), t


def link_weights(
    vertices: Float[np.ndarray, "V 3"],
    skeleton: Skeleton,
    *,
    faces: Int[np.ndarray, "F 3"] | None = None,
    blend: float = 0.0015,
    max_influences: int = 4,
    smooth_iterations: int = 3,
) -> Float[np.ndarray, "V 20"]:
    """Skinning weights from the distances to the 20 link segments at rest.

    w_j ∝ exp(−(d_j − min_k d_k) / `blend`) with d_j the distance of a vertex to link j [m]:
    continuous in the vertex position, rigid per link away from the joints, blended over a few
    `blend` lengths where two links are about equally near (at the joints and in the webs
    between fingers). With `faces`, the weights are then diffused `smooth_iterations` times
    over the mesh (each vertex halfway toward the mean of its neighbours), which spreads the
    quick change across a finger web over a few edges instead of one. Finally only the
    `max_influences` largest are kept (and none under 1e-6) and rows are normalised.

    **Returns:** (V, 20) float64, rows >= 0 summing to 1.

    **Raises:** `ValueError` naming the argument: vertices not (V, 3) or not finite, faces not
    (F, 3) integers in [0, V), `blend` not a finite length > 0, `max_influences` not an
    integer in [1, 20], `smooth_iterations` not an integer >= 0.
    """
    starts, ends = skeleton_links(skeleton)
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"`vertices` must have shape (V, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("`vertices` contains NaN or infinite values")
    if faces is not None:
        f = np.asarray(faces)
        if f.ndim != 2 or f.shape[1] != 3 or not (f.size == 0 or np.issubdtype(f.dtype, np.integer)):
            raise ValueError(f"`faces` must be an (F, 3) integer array, got shape {f.shape} and dtype {f.dtype}")
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ValueError(f"`faces` index vertices out of range [0, {len(v)}): min {int(f.min())}, max {int(f.max())}")
    return _link_weights(v, starts, ends, blend, max_influences, faces=faces, smooth_iterations=smooth_iterations)


def _check_weight_options(blend, max_influences, smooth, smooth_name):
    blend = _check_positive("blend", blend, " [m]")  # a NaN blend once gave NaN weights
    n = len(JOINT_NAMES)
    if not is_integer(max_influences) or not 1 <= max_influences <= n:
        raise ValueError(f"`max_influences` must be an integer in [1, {n}], got {max_influences!r}")
    return blend, int(max_influences), _check_int(smooth_name, smooth, 0)


def _link_weights(vertices, starts, ends, blend, max_influences, faces=None, smooth_iterations=0):
    blend, max_influences, smooth_iterations = _check_weight_options(blend, max_influences, smooth_iterations, "smooth_iterations")
    d, _ = _segment_distances(vertices, starts, ends)
    w = np.exp(-(d - d.min(axis=1, keepdims=True)) / blend)
    w /= w.sum(axis=1, keepdims=True)
    if faces is not None and smooth_iterations > 0:
        import scipy.sparse as sp

        f = np.asarray(faces, dtype=np.int64)
        rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
        cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
        adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(vertices),) * 2)
        adj.data[:] = 1.0  # duplicates (each edge is in two triangles) count once
        deg = np.asarray(adj.sum(axis=1)).ravel()
        mean = sp.diags(1.0 / np.where(deg > 0, deg, 1.0)) @ adj
        for _ in range(smooth_iterations):
            w = 0.5 * w + 0.5 * (mean @ w)
    if max_influences < w.shape[1]:
        top = np.argpartition(-w, max_influences - 1, axis=1)[:, :max_influences]
        kept = np.zeros_like(w)
        np.put_along_axis(kept, top, np.take_along_axis(w, top, axis=1), axis=1)
        w = kept
    w = np.where(w >= 1e-6, w, 0.0)  # negligible influences out (sparser skinning)
    return w / w.sum(axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------
# Normals for a bare cloud
# --------------------------------------------------------------------------------------------


def _estimate_normals(points, starts, ends, k=12):
    """PCA normals of the k nearest neighbours, oriented away from the nearest link."""
    from scipy.spatial import cKDTree

    tree = cKDTree(points)
    _, idx = tree.query(points, k=min(k, len(points)), workers=-1)
    nb = points[idx]
    nb = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    n = vecs[:, :, 0]
    d, t = _segment_distances(points, starts, ends)
    j = np.argmin(d, axis=1)
    closest = starts[j] + t[np.arange(len(points)), j][:, None] * (ends[j] - starts[j])
    flip = np.einsum("ni,ni->n", n, points - closest) < 0
    n[flip] *= -1.0
    return n


# --------------------------------------------------------------------------------------------
# Method "implicit"
# --------------------------------------------------------------------------------------------


class _Field:
    """Smoothed signed distance to an oriented cloud (Gaussian-weighted tangent planes)."""

    def __init__(self, points, normals, k, sigma):
        from scipy.spatial import cKDTree

        self.points, self.normals = points, normals
        self.tree = cKDTree(points)
        self.k, self.sigma = k, sigma

    def __call__(self, x, with_gradient=False):
        dist, idx = self.tree.query(x, k=self.k, workers=-1)
        p = self.points[idx]
        n = self.normals[idx]
        w = np.exp(-0.5 * (dist / self.sigma) ** 2 + 0.5 * (dist[:, :1] / self.sigma) ** 2)
        w /= w.sum(axis=1, keepdims=True)
        f = np.einsum("nk,nk->n", w, np.einsum("nki,nki->nk", x[:, None, :] - p, n))
        if with_gradient:
            g = np.einsum("nk,nki->ni", w, n)
            return f, g, dist[:, 0]
        return f, dist[:, 0]


_MAX_VOXELS = 5e7  # the default hand's grid has about 1e5 (5e7: some 500,000 triangles)


def _implicit_mesh(points, normals, voxel_size, k, sigma, band_voxels, smooth_iterations):
    import trimesh
    from scipy import ndimage
    from skimage.measure import marching_cubes

    h = float(voxel_size)
    pad = (band_voxels + 2) * h
    lo = points.min(axis=0) - pad
    hi = points.max(axis=0) + pad
    shape = np.ceil((hi - lo) / h).astype(int) + 1
    if np.prod(shape.astype(float)) > _MAX_VOXELS:  # NumPy's MemoryError, or the machine's memory, otherwise
        raise ValueError(
            f"`cloud` spans {np.round(hi - lo - 2 * pad, 3).tolist()} m: a grid of {np.prod(shape.astype(float)):.3g} voxels "
            f"of {h * 1000:.3g} mm, more than {_MAX_VOXELS:.0e}; remove stray points or choose a larger `voxel_size` "
            "(or fewer `target_triangles`)"
        )
    axes = [lo[i] + h * np.arange(shape[i]) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    fld = _Field(points, normals, k, sigma)
    band = band_voxels * h
    # Which grid nodes are near the cloud: a distance transform of the voxelised cloud (fast);
    # the k-neighbour field is evaluated only there.
    occupied = np.zeros(shape, dtype=bool)
    cell = np.clip(np.rint((points - lo) / h).astype(np.int64), 0, shape - 1)
    occupied[cell[:, 0], cell[:, 1], cell[:, 2]] = True
    near = (ndimage.distance_transform_edt(~occupied) <= band_voxels).ravel()
    f = np.full(len(grid), band)
    f[near], _ = fld(grid[near])
    far = (~near).reshape(shape)
    # Far from the cloud the tangent planes say little: the sign comes from a flood fill.
    labels, _ = ndimage.label(far)  # pyright: ignore[reportGeneralTypeIssues]  (scipy's stub also allows an int: that is for output=)
    border = np.unique(
        np.concatenate(
            [labels[0].ravel(), labels[-1].ravel(), labels[:, 0].ravel(), labels[:, -1].ravel(),
             labels[:, :, 0].ravel(), labels[:, :, -1].ravel()]
        )
    )
    outside = np.isin(labels, border[border > 0])
    vol = np.clip(f.reshape(shape), -band, band)
    vol = np.where(far, np.where(outside, band, -band), vol)
    vol[0], vol[-1], vol[:, 0], vol[:, -1], vol[:, :, 0], vol[:, :, -1] = band, band, band, band, band, band
    verts, faces, _, _ = marching_cubes(vol, level=0.0, spacing=(h, h, h))
    verts = verts + lo
    mesh = trimesh.Trimesh(verts, faces, process=True)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    if smooth_iterations:
        trimesh.smoothing.filter_taubin(mesh, iterations=smooth_iterations)
    # Project onto the zero level of the fine field (removes the grid's interpolation error).
    v = np.asarray(mesh.vertices, dtype=np.float64)
    for _ in range(3):
        fv, gv, _ = fld(v, with_gradient=True)
        gn = np.linalg.norm(gv, axis=1, keepdims=True)
        ok = gn[:, 0] > 1e-6
        step = np.where(ok[:, None], fv[:, None] * gv / np.where(ok[:, None], gn**2, 1.0), 0.0)
        step = np.clip(step, -0.5 * h, 0.5 * h)
        v = v - step
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    if mesh.volume < 0:
        mesh.invert()
    return np.asarray(mesh.vertices), np.asarray(mesh.faces, dtype=np.int32)


# --------------------------------------------------------------------------------------------
# Method "paper"
# --------------------------------------------------------------------------------------------

_GROUPS = ("palm", "T", "I", "M", "R", "L")


def _polylines(positions, tips, axis, s_range):
    """Per link group, the polyline its sections are taken around (extended past its ends).

    The palm is one group, from the wrist to the centroid of the four knuckles (MCP joints):
    inside the palm the metacarpals lie side by side and each would see only two scraps of
    the section, so the palm's sections are taken around one centre, as a closed ring. The
    fingers run from their MCP joint (joint 2) to the tip, the thumb from its CMC joint."""
    ext = 2.0 * (s_range[1] - s_range[0])
    lines = {}
    knuckles = np.mean([positions[JOINT_NAMES.index(f"{g}2")] for g in "IMRL"], axis=0)
    palm_dir = knuckles - positions[0]
    palm_dir /= np.linalg.norm(palm_dir)
    lines["palm"] = np.stack([positions[0] - ext * palm_dir, positions[0], knuckles])
    for g in _GROUPS[1:]:
        first = 1 if g == "T" else 2
        js = [j for j, n in enumerate(JOINT_NAMES) if n.startswith(g) and int(n[1:]) >= first]
        pts = [positions[j] for j in js] + [tips[_GROUPS.index(g) - 1]]
        last = pts[-1] - pts[-2]
        last /= np.linalg.norm(last)
        pts.append(pts[-1] + 0.5 * ext * last)
        lines[g] = np.stack(pts)
    return lines


def _crossing(line, s_line, s):
    """First point where the polyline crosses the plane s (None if it does not)."""
    a, b = s_line[:-1], s_line[1:]
    hit = np.flatnonzero(((a - s) * (b - s) <= 0) & (a != b))
    if len(hit) == 0:
        return None
    i = hit[0]
    t = (s - a[i]) / (b[i] - a[i])
    return line[i] + t * (line[i + 1] - line[i])


def _section_ring(q, n_angles):
    """Eq. (9)-(10) on one section of one link.

    `q` (n, 2): in-plane coordinates of the section's points around the link's crossing. The
    points' polar angles lie in atan2's range, so θmin = −π and θmax = π (the same start on
    every plane keeps consecutive rings untwisted); θ*_i = θmin + (θmax − θmin) i / n_angles,
    and each r*_i is interpolated linearly between the two points nearest in angle on either
    side (cyclically). Returns (angles, radii, largest angular gap [rad])."""
    theta = np.arctan2(q[:, 1], q[:, 0])
    r = np.hypot(q[:, 0], q[:, 1])
    order = np.argsort(theta)
    theta, r = theta[order], r[order]
    gap = float(np.max(np.diff(np.concatenate([theta, theta[:1] + 2 * np.pi]))))
    new = -np.pi + 2 * np.pi * np.arange(n_angles) / n_angles
    rr = np.interp(new, theta, r, period=2 * np.pi)
    return new, rr, gap


def _paper_mesh(points, positions, tips, n_sections, n_angles, min_points):
    axis = _long_axis(positions, tips)
    # In-plane basis: e1 = the palm normal component orthogonal to the axis (any fixed choice).
    ref = np.cross(axis, tips[4] - tips[1])
    e1 = ref / np.linalg.norm(ref)
    e2 = np.cross(axis, e1)
    s = points @ axis
    s_min, s_max = float(s.min()), float(s.max())
    step = (s_max - s_min) / n_sections
    planes = s_min + (np.arange(n_sections) + 0.5) * step
    plane_of = np.clip(np.floor((s - s_min) / step).astype(int), 0, n_sections - 1)
    lines = _polylines(positions, tips, axis, (s_min, s_max))

    rings = {g: [None] * n_sections for g in _GROUPS}  # (angles, radii, closed, centre)
    counts = {g: np.zeros(n_sections, int) for g in _GROUPS}
    present = {g: np.zeros(n_sections, bool) for g in _GROUPS}
    gaps = {g: np.zeros(n_sections) for g in _GROUPS}
    sections = []
    for k in range(n_sections):
        centres, names = [], []
        for g in _GROUPS:
            c = _crossing(lines[g], lines[g] @ axis, planes[k])
            if c is not None:
                centres.append(c)
                names.append(g)
                present[g][k] = True
        sections.append(len(names))
        sel = np.flatnonzero(plane_of == k)
        if not names or len(sel) == 0:
            continue
        proj = points[sel] + (planes[k] - s[sel])[:, None] * axis  # onto the plane
        centres = np.stack(centres)
        d = np.linalg.norm(proj[:, None, :] - centres[None], axis=-1)
        owner = np.argmin(d, axis=1)
        for gi, g in enumerate(names):
            mine = proj[owner == gi] - centres[gi]
            counts[g][k] = len(mine)
            if len(mine) < min_points:
                continue
            q = np.stack([mine @ e1, mine @ e2], axis=-1)
            ang, rad, gap = _section_ring(q, n_angles)
            gaps[g][k] = gap
            rings[g][k] = (ang, rad, True, centres[gi])

    # Fill sparse sections between the first and last good section of each group.
    fill_ins = []
    for g in _GROUPS:
        good = [k for k in range(n_sections) if rings[g][k] is not None]
        if not good:
            continue
        for k in range(good[0] + 1, good[-1]):
            if rings[g][k] is not None:
                continue
            below = max(j for j in good if j < k)
            above = min(j for j in good if j > k)
            a, b = rings[g][below], rings[g][above]
            t = (k - below) / (above - below)
            centre = _crossing(lines[g], lines[g] @ axis, planes[k])
            if centre is None:
                centre = (1 - t) * a[3] + t * b[3]
                centre = centre + (planes[k] - centre @ axis) * axis
            rings[g][k] = (a[0], (1 - t) * a[1] + t * b[1], True, centre)
            fill_ins.append((g, k))
    if fill_ins:
        warnings.warn(
            f"surface build: {len(fill_ins)} section(s) with fewer than {min_points} points were "
            f"filled from their neighbours: {fill_ins}",
            stacklevel=3,
        )

    verts, faces, blocks = [], [], []  # blocks: one id per strip or fan appended to faces
    base, ring_pts = {}, {}
    nv = 0
    for g in _GROUPS:
        for k in range(n_sections):
            ring = rings[g][k]
            if ring is None:
                continue
            ang, rad, closed, centre = ring
            pts = centre + rad[:, None] * (np.cos(ang)[:, None] * e1 + np.sin(ang)[:, None] * e2)
            base[(g, k)] = nv
            ring_pts[(g, k)] = pts
            verts.append(pts)
            nv += len(pts)
    i = np.arange(n_angles)
    j = (i + 1) % n_angles
    for g in _GROUPS:
        ks = [k for k in range(n_sections) if rings[g][k] is not None]
        for k0, k1 in zip(ks[:-1], ks[1:]):
            if k1 != k0 + 1:
                continue
            a0, a1 = base[(g, k0)], base[(g, k1)]
            wrap = rings[g][k0][2] and rings[g][k1][2]
            m = n_angles if wrap else n_angles - 1
            faces.append(np.stack([a0 + i[:m], a0 + j[:m], a1 + j[:m]], -1))
            faces.append(np.stack([a0 + i[:m], a1 + j[:m], a1 + i[:m]], -1))
            blocks += [len(set(blocks))] * 2  # one strip: both halves together
        if not ks:
            continue
        # Close a finger's tip and the palm's wrist end by a fan around an apex on the axis.
        kk = ks[0] if g == "palm" else ks[-1]
        if not rings[g][kk][2]:
            continue
        centre = rings[g][kk][3]
        if g == "palm":
            apex = centre + (s_min - planes[kk]) * axis
        else:
            # The tip: the farthest point beyond the last section along the finger's last bone,
            # within the last ring's radius of that bone's line.
            d = lines[g][-1] - lines[g][-2]
            d /= np.linalg.norm(d)
            radius = float(np.max(rings[g][kk][1]))
            rel = points - centre
            along = rel @ d
            radial = np.linalg.norm(rel - along[:, None] * d, axis=1)
            beyond = (along > 0) & (radial < radius) & (s > planes[kk] - 0.5 * step)
            apex = centre + (float(along[beyond].max()) if beyond.any() else 0.0) * d
        verts.append(apex[None])
        faces.append(np.stack([np.full(n_angles, nv), base[(g, kk)] + i, base[(g, kk)] + j], -1))
        blocks.append(len(set(blocks)))
        nv += 1
    vertices = np.concatenate(verts, axis=0)
    block_of = np.concatenate([np.full(len(f), b) for f, b in zip(faces, blocks)])
    faces = np.concatenate(faces, axis=0).astype(np.int32)
    # Orient every strip and fan outward, away from the links, as a whole (by the vote of its
    # triangles): a triangle alone can lie nearer another link than its own (the palm's near
    # the thumb, a finger's in a crotch) and would be turned inward.
    faces = _orient_outward(vertices, faces, positions, tips, block_of)
    report = {
        "n_sections": n_sections,
        "n_angles": n_angles,
        "long_axis": axis.tolist(),
        "sections": sections,
        "section_points": {g: counts[g].tolist() for g in _GROUPS},
        "fill_ins": fill_ins,
    }
    return vertices, faces, report


def _orient_outward(vertices, faces, positions, tips, blocks):
    starts, ends = _links_from_positions(positions, tips)
    tri = vertices[faces]
    c = tri.mean(axis=1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    d, t = _segment_distances(c, starts, ends)
    j = np.argmin(d, axis=1)
    closest = starts[j] + t[np.arange(len(c)), j][:, None] * (ends[j] - starts[j])
    inward = np.einsum("ni,ni->n", n, c - closest) < 0
    flip = (np.bincount(blocks, inward) > 0.5 * np.bincount(blocks))[blocks]
    faces = faces.copy()
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return faces


# --------------------------------------------------------------------------------------------
# The public builder
# --------------------------------------------------------------------------------------------


def build_surface(
    cloud,
    skeleton: Skeleton,
    *,
    method: Literal["implicit", "paper"] = "implicit",
    n_sections: int = 50,
    n_angles: int = 10,
    transform: Float[np.ndarray, "4 4"] | None = None,
    normals: Float[np.ndarray, "N 3"] | None = None,
    target_triangles: int = 8000,
    voxel_size: float | None = None,
    min_points: int | None = None,
    blend: float = 0.0015,
    max_influences: int = 4,
    smooth_weights: int = 3,
) -> SurfaceBuild:
    """The rest surface of the hand from a cloud of its whole shape and the skeleton.

    **Arguments:**

    - `cloud`: a `jaxhand.scan.MergedScan` (points and normals) or an (N, 3) array of points
      [m] in the cloud's frame.
    - `skeleton`: the `Skeleton` settled into the shape: at θ = 0 it must lie inside the hand
      once `transform` is applied to the cloud (checked roughly: the cloud within a factor 3 of
      the skeleton's size, the joints within 3 cm of the cloud in the median).
    - `method`: `"implicit"` (default: watertight, the more accurate) or `"paper"` (Fig. 4).
    - `n_sections`, `n_angles`: the paper's 50 planes and 10 angles per link and plane.
    - `transform`: (4, 4) skeleton_from_cloud rigid transform; `None` = identity.
    - `normals`: (N, 3) outward normals for an array cloud (finite, non-zero; normalised here);
      `None` estimates them (PCA of 12 neighbours, oriented away from the nearest link).
    - `target_triangles`: the implicit mesh's size (sets the voxel size; about ±15 %).
    - `voxel_size`: [m], overrides `target_triangles`.
    - `min_points`: fewest points for a section of one link (paper method); sparser ones are
      filled from neighbouring sections, with a warning and an entry in `report["fill_ins"]`.
      `None` = `n_angles`.
    - `blend`, `max_influences`, `smooth_weights` (its `smooth_iterations`): see `link_weights`.

    **Returns:** a `SurfaceBuild` (vertices, faces, weights (V, 20), report).
    """
    from .scan import MergedScan

    timings = {}
    t0 = time.perf_counter()
    if isinstance(cloud, MergedScan):
        points = np.asarray(cloud.points, dtype=np.float64)
        if normals is None:
            normals = cloud.normals
    else:
        points = np.asarray(cloud, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"`cloud` must be a MergedScan or an (N, 3) array, got shape {points.shape}")
    if len(points) < 100:
        raise ValueError(f"`cloud` has only {len(points)} points; need at least 100")
    if not np.isfinite(points).all():
        raise ValueError("`cloud` contains NaN or infinite points")
    if method not in ("implicit", "paper"):
        raise ValueError(f"`method` must be 'implicit' or 'paper', got {method!r}")
    _check_weight_options(blend, max_influences, smooth_weights, "smooth_weights")  # before the meshing, not after
    n_sections = _check_int("n_sections", n_sections, 2)
    n_angles = _check_int("n_angles", n_angles, 3)
    if min_points is not None:
        min_points = _check_int("min_points", min_points, 1)
    if voxel_size is not None:
        voxel_size = _check_positive("voxel_size", voxel_size, " [m]")
    elif not (is_real_number(target_triangles)
              and np.isfinite(target_triangles) and target_triangles >= 100):
        raise ValueError(f"`target_triangles` must be a finite number >= 100, got {target_triangles!r}")
    if normals is not None:
        normals = np.asarray(normals, dtype=np.float64)
        if normals.shape != points.shape:
            raise ValueError(f"`normals` must have shape {points.shape}, got {normals.shape}")
        if not np.isfinite(normals).all():
            raise ValueError("`normals` contains NaN or infinite values")
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        if not (length > 0).all():
            raise ValueError(f"`normals` has {int(np.sum(length == 0))} zero vectors; outward normals are needed")
        normals = normals / length  # the field's tangent planes measure distance along unit normals
    if transform is not None:
        transform = np.asarray(transform, dtype=np.float64)
        if transform.shape != (4, 4):
            raise ValueError(f"`transform` must be a (4, 4) matrix, got shape {transform.shape}")
        rot = transform[:3, :3]
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) or np.linalg.det(rot) < 0:
            raise ValueError("`transform` must be rigid (a proper rotation and a translation)")
        points = points @ rot.T + transform[:3, 3]
        if normals is not None:
            normals = normals @ rot.T
    positions, tips = _rest_geometry(skeleton)
    _check_skeleton_in_cloud(points, positions, tips)
    starts, ends = _links_from_positions(positions, tips)
    timings["setup"] = time.perf_counter() - t0

    report: dict = {"method": method, "cloud_points": int(len(points))}
    t0 = time.perf_counter()
    if method == "implicit":
        if normals is None:
            normals = _estimate_normals(points, starts, ends)
            timings["normals"] = time.perf_counter() - t0
            t0 = time.perf_counter()
        spacing = _median_spacing(points)
        sigma = max(2.0 * spacing, 1e-4)
        if voxel_size is None:
            area = _estimate_area(points)
            h = float(np.sqrt(_TRIANGLES_PER_AREA_H2 * area / target_triangles))
        else:
            h = voxel_size
        vertices, faces = _implicit_mesh(points, normals, h, 16, sigma, 3, 5)
        report["voxel_size"] = h
        report["field_sigma"] = sigma
    else:
        vertices, faces, rep = _paper_mesh(
            points, positions, tips, n_sections, n_angles, n_angles if min_points is None else min_points
        )
        report.update(rep)
    timings["polygonization"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    weights = _link_weights(
        vertices, starts, ends, blend, max_influences, faces=faces, smooth_iterations=smooth_weights
    )
    timings["weights"] = time.perf_counter() - t0

    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    report.update(
        vertices=int(len(vertices)),
        triangles=int(len(faces)),
        watertight=bool(mesh.is_watertight and mesh.is_winding_consistent),
        timings_s=timings,
    )
    return SurfaceBuild(vertices, faces.astype(np.int32), weights, report)


def _check_skeleton_in_cloud(points, positions, tips):
    """Refuse a cloud the skeleton does not sit in (a wrong `transform`, other units): the
    weights would go to links centimetres away, and the mesh (normals oriented away from them)
    would be nonsense, without a word."""
    joints = np.concatenate([positions, tips])
    lo, hi = np.percentile(points, [1, 99], axis=0)  # a few stray points do not count
    ratio = np.linalg.norm(hi - lo) / max(float(np.linalg.norm(joints.max(axis=0) - joints.min(axis=0))), 1e-12)
    if not 1 / 3 < ratio < 3:
        raise ValueError(
            f"`cloud` is {ratio:.3g} times the size of the skeleton: are both in metres (and `transform` skeleton_from_cloud)?"
        )
    from scipy.spatial import cKDTree

    # A joint lies inside a finger, the palm or the wrist: within a couple of centimetres of the
    # skin (the default hand's: 8 mm in the median, 20 mm at most).
    far = float(np.median(cKDTree(points).query(positions)[0]))
    if far > _MAX_JOINT_DEPTH:
        raise ValueError(
            f"`skeleton` does not lie in the cloud: its joints are {far * 1000:.0f} mm from the nearest cloud point "
            f"(median; inside a hand, under {_MAX_JOINT_DEPTH * 1000:.0f}); `transform` must carry the cloud into the "
            "skeleton's frame (skeleton_from_cloud)"
        )


_MAX_JOINT_DEPTH = 0.03  # [m] median distance from the joints to the cloud beyond which the skeleton is not in it


# Marching cubes gives about this many triangles per (area / voxel_size^2) on a hand
# (measured on the default replica; the count lands within about 10 % of the target).
_TRIANGLES_PER_AREA_H2 = 3.09


def _estimate_area(points, h=0.01):
    """Surface area of the sampled shape from the number of voxels its points occupy: a
    surface of area A crosses about 1.5 A / h^2 voxels of size h (mean of |nx|+|ny|+|nz|)."""
    keys = np.floor((points - points.min(axis=0)) / h).astype(np.int64)
    n = len(np.unique(keys[:, 0] * 1_000_003 * 1_000_003 + keys[:, 1] * 1_000_003 + keys[:, 2]))
    return n * h * h / 1.5


def _median_spacing(points, n=2000):
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(0)
    sub = points[rng.choice(len(points), size=min(n, len(points)), replace=False)]
    d, _ = cKDTree(points).query(sub, k=2)
    return float(np.median(d[:, 1]))


def surface_from_scans(palm, back, skeleton: Skeleton, *, transform=None, merge_options=None, **opts) -> SurfaceBuild:
    """The whole pipeline: merge the two scans (`jaxhand.scan.merge_scans`) and build the
    surface (`build_surface`).

    **Arguments:** `palm`, `back` (`RangeScan`); `skeleton`; `transform` (4, 4)
    skeleton_from_palm-scan: `None` takes the inverse of the palm scan's recorded placement
    `palm.scanner_from_object` (the simulator's truth, standing in for the paper's manual
    settling of the skeleton); `merge_options` dict for `merge_scans`; `opts` for
    `build_surface`.

    **Returns:** the `SurfaceBuild`; its report also holds the merge's report under `"merge"`.
    """
    from .scan import merge_scans

    merged = merge_scans(palm, back, **(merge_options or {}))
    if transform is None:
        transform = np.linalg.inv(palm.scanner_from_object)
    build = build_surface(merged, skeleton, transform=transform, **opts)
    build.report["merge"] = merged.report
    return build


# --------------------------------------------------------------------------------------------
# Accuracy against a reference mesh
# --------------------------------------------------------------------------------------------


def surface_error(
    vertices: Float[np.ndarray, "V 3"],
    faces: Int[np.ndarray, "F 3"],
    reference,
    *,
    n_samples: int = 20000,
    far: float = 0.002,
    seed: int = 0,
) -> dict:
    """Distances between a rebuilt surface and the reference mesh (the replica), both in the
    same frame [m].

    `n_samples` points are drawn uniformly by area on each surface; their distances to the
    other surface come from `trimesh.proximity.closest_point` (exact point-to-triangle).

    **Returns:** dict with `chamfer_mean_mm` (the mean of the two directed mean distances),
    `chamfer_p95_mm` (95th percentile of all distances, both directions pooled),
    `to_reference_mean_mm`, `to_reference_p95_mm`, `from_reference_mean_mm`,
    `from_reference_p95_mm`, `share_far` (share of the reference's area farther than `far`
    from the rebuilt surface), `watertight`.
    """
    import trimesh
    from trimesh.proximity import closest_point

    n_samples = _check_int("n_samples", n_samples, 1)
    far = _check_positive("far", far, " [m]")  # a NaN `far` reported no area far, as for a perfect surface
    v, f = np.asarray(vertices, dtype=np.float64), np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or not np.isfinite(v).all():
        raise ValueError(f"`vertices` must be a finite (V, 3) array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or not len(f) or not np.issubdtype(f.dtype, np.integer) or f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"`faces` must be a non-empty (F, 3) integer array indexing the {len(v)} vertices, got shape {f.shape}")
    rebuilt = trimesh.Trimesh(v, f, process=False)
    reference = reference if isinstance(reference, trimesh.Trimesh) else trimesh.Trimesh(*reference)
    a, _ = trimesh.sample.sample_surface(rebuilt, n_samples, seed=seed)
    b, _ = trimesh.sample.sample_surface(reference, n_samples, seed=seed + 1)
    _, d_ab, _ = closest_point(reference, a)
    _, d_ba, _ = closest_point(rebuilt, b)
    pooled = np.concatenate([d_ab, d_ba])
    mm = 1000.0
    return {
        "chamfer_mean_mm": float(0.5 * (d_ab.mean() + d_ba.mean()) * mm),
        "chamfer_p95_mm": float(np.percentile(pooled, 95) * mm),
        "to_reference_mean_mm": float(d_ab.mean() * mm),
        "to_reference_p95_mm": float(np.percentile(d_ab, 95) * mm),
        "from_reference_mean_mm": float(d_ba.mean() * mm),
        "from_reference_p95_mm": float(np.percentile(d_ba, 95) * mm),
        "share_far": float(np.mean(d_ba > far)),
        "watertight": bool(rebuilt.is_watertight and rebuilt.is_winding_consistent),
    }
