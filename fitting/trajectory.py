"""Temporal smoothing of per-frame estimates, with gaps filled: the time term of `track`.

`smooth_trajectory` solves, for each column of a (T, D) trajectory ``y`` with per-frame weights
``w`` (the inverse variance of each frame's estimate, 0 where a frame has none)::

    minimise  Σ_t w_t (x_t − y_t)²  +  λ Σ_t (x_{t+1} − x_t)²

a random-walk prior on the motion (λ = `smoothness`², `smoothness` being the smoother's time
scale in frames at unit weights). It is a tridiagonal linear system per column, solved exactly
(`scipy.linalg.solveh_banded`). Frames of weight 0 are filled: linearly between their
neighbours, held constant before the first and after the last estimate.

`smooth_roots` does the same for rigid transforms: the translations as above, the rotations as
unit quaternions (signs made continuous, smoothed, renormalised), which is accurate while the
rotation changes by well under 90 degrees between weighted frames.
"""

from __future__ import annotations

import numpy as np

# SciPy is imported where it is used (it took 0.4 s of ``import jaxhand.fitting``).

__all__ = ["smooth_trajectory", "smooth_roots"]


def _check_weights(weights, shape, name: str) -> np.ndarray:
    w = np.asarray(weights, np.float64)
    if w.ndim == 1:
        w = np.broadcast_to(w[:, None], shape)
    if w.shape != shape:
        raise ValueError(f"{name}: expected shape ({shape[0]},) or {shape}, got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"{name}: weights must be finite and non-negative")
    return w


def smooth_trajectory(values, weights, smoothness: float = 1.0) -> np.ndarray:
    """The smoothed (and gap-filled) trajectory (see the module docstring).

    **Arguments:**

    - `values`: (T, D) per-frame estimates; entries where the weight is 0 are ignored (NaN
      allowed there).
    - `weights`: (T,) or (T, D) non-negative weights (inverse variances, in units of the
      values⁻²; 0 = no estimate).
    - `smoothness`: time scale of the smoother [frames] at unit weights (λ = smoothness²);
      0 keeps the estimates as they are and only fills the gaps; a huge one gives each column's
      weighted mean (λ is held at 1e8 times the column's total weight).

    **Returns:** (T, D) float64.

    **Raises:** `ValueError` for mismatched shapes, negative or non-finite weights, a column
    without any weighted frame, or NaN where the weight is positive.
    """
    from scipy.linalg import solveh_banded

    y = np.asarray(values, np.float64)
    if y.ndim != 2 or y.shape[0] < 1:
        raise ValueError(f"values: expected shape (T, D) with T >= 1, got {y.shape}")
    w = _check_weights(weights, y.shape, "weights")
    if not (np.isfinite(smoothness) and smoothness >= 0):
        raise ValueError(f"smoothness: expected a non-negative number of frames, got {smoothness!r}")
    if np.any((w > 0) & ~np.isfinite(y)):
        raise ValueError("values: NaN or inf in a frame of positive weight")
    empty = ~np.any(w > 0, axis=0)
    if empty.any():
        raise ValueError(f"weights: columns {np.flatnonzero(empty).tolist()} have no frame of positive weight")
    y = np.where(w > 0, y, 0.0)
    t, d = y.shape
    out = np.empty_like(y)
    # A tiny first-difference term even at smoothness 0 fills the gaps (and only the gaps:
    # weighted frames then keep their values to ~1e-9 relative).
    lam = max(float(smoothness) * float(smoothness), 1e-9 * float(np.max(w)))  # (inf, not OverflowError, past 1e154)
    for j in range(d):
        if t == 1:
            out[0, j] = y[0, j]
            continue
        # Past 1e8 times the column's total weight the answer is its weighted mean (to ~1e-7 of
        # the values' spread) and the matrix too near singular for Cholesky: held there.
        lam_j = min(lam, 1e8 * float(np.sum(w[:, j])))
        diag = w[:, j].copy()
        diag[:-1] += lam_j
        diag[1:] += lam_j
        banded = np.zeros((2, t))
        banded[0, 1:] = -lam_j  # the superdiagonal, upper form
        banded[1] = diag
        out[:, j] = solveh_banded(banded, w[:, j] * y[:, j])
    return out


def smooth_roots(roots, weights, smoothness: float = 1.0) -> np.ndarray:
    """Smoothed (and gap-filled) rigid transforms (see the module docstring).

    **Arguments:**

    - `roots`: (T, 4, 4) rigid transforms (NaN allowed where the weight is 0).
    - `weights`: (T,) non-negative weights; `smoothness`: as in `smooth_trajectory`.

    **Returns:** (T, 4, 4) rigid transforms.
    """
    from scipy.spatial.transform import Rotation

    r = np.asarray(roots, np.float64)
    if r.ndim != 3 or r.shape[1:] != (4, 4):
        raise ValueError(f"roots: expected shape (T, 4, 4), got {r.shape}")
    w = np.asarray(weights, np.float64)
    if w.shape != (r.shape[0],):
        raise ValueError(f"weights: expected shape ({r.shape[0]},), got {w.shape}")
    good = w > 0
    if not good.any():
        raise ValueError("weights: no frame of positive weight")
    quat = np.full((r.shape[0], 4), np.nan)
    quat[good] = Rotation.from_matrix(r[good, :3, :3]).as_quat()
    # q and -q are one rotation: flip each to the side of the previous weighted one
    prev = None
    for i in np.flatnonzero(good):
        if prev is not None and quat[i] @ prev < 0:
            quat[i] = -quat[i]
        prev = quat[i]
    q = smooth_trajectory(quat, w, smoothness)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    out = np.tile(np.eye(4), (r.shape[0], 1, 1))
    out[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    out[:, :3, 3] = smooth_trajectory(np.where(good[:, None], r[:, :3, 3], 0.0), w, smoothness)
    return out
