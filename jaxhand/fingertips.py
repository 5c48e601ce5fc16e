"""Fingertips on the skin: where each finger's last bone leaves the surface.

The fingertip keypoints of hand tracking and of hand data sets mark the end of the finger: the
WebXR and OpenXR ``*-tip`` joints of a tracking runtime (an Oculus Quest puts them 22-25 mm beyond
the last joint of an adult hand), and the fingertip landmarks of the 21-point keypoint sets.
A rigged mesh's own tip nodes need not: those of the WebXR generic hand (the default hand) sit
about 1 cm inside the finger, near the centre of the fingertip's pad, 12 mm beyond the last
joint. A skeleton whose tips are short by a centimetre makes every fit to such data bend or
stretch the fingers to reach them.

`jaxhand.skeleton.fingertips_on_skin` moves each tip along the line of its last bone (from the
joint that carries it through the tip) to the last point where that line crosses the surface at
rest (`skin_reach`). The direction of each tip's bone is kept; only its length changes.
"""

from __future__ import annotations

import numpy as np
from jaxtyping import ArrayLike, Float, Int

__all__ = ["skin_reach"]

_PARALLEL = 1e-12  # |det| below which a ray runs parallel to a triangle's plane


def _last_crossing(origin: np.ndarray, direction: np.ndarray, triangles: np.ndarray) -> float:
    """The largest t > 0 where ``origin + t · direction`` crosses one of the (F, 3, 3) triangles
    (Möller-Trumbore, all triangles at once), or NaN where the ray crosses none."""
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    p = np.cross(direction, e2)
    det = np.einsum("fi,fi->f", e1, p)
    ok = np.abs(det) > _PARALLEL * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origin - v0
    u = np.einsum("fi,fi->f", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("fi,fi->f", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    return float(t[hit].max()) if np.any(hit) else float("nan")


def skin_reach(
    origins: Float[ArrayLike, "n 3"],
    directions: Float[ArrayLike, "n 3"],
    vertices: Float[ArrayLike, "V 3"],
    faces: Int[ArrayLike, "F 3"],
) -> np.ndarray:
    """How far each line runs before it leaves the skin for the last time: (n,) the largest
    ``t > 0`` at which ``origin + t · direction`` crosses a triangle of the mesh [the units of
    `vertices`, per unit of `direction`], NaN for a line that crosses none.

    **Raises:** `ValueError` for arrays of the wrong shape, non-finite vertices or face indices
    out of range.
    """
    o = np.asarray(origins, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if o.ndim != 2 or o.shape[1] != 3 or d.shape != o.shape:
        raise ValueError(f"skin_reach: origins and directions must both have shape (n, 3), got {o.shape} and {d.shape}")
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3:
        raise ValueError(f"skin_reach: vertices must have shape (V, 3) with V >= 3, got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("skin_reach: vertices contain NaN or inf")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"skin_reach: faces must be a non-empty (F, 3) integer array, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"skin_reach: faces index vertices 0..{len(v) - 1}, got indices {f.min()}..{f.max()}")
    triangles = v[f]
    return np.array([_last_crossing(a, b, triangles) for a, b in zip(o, d)])
