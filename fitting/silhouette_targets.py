"""Targets for fitting soft silhouettes to hard masks, shared by the pose and energy fits.

The soft silhouette ``1 − Π(1 − D)`` of a fine mesh is dilated: many small faces near a contour
pixel each add a little, so its 0.5 level lies up to a pixel outside the true contour at 64 px.
Comparing it with a hard mask would shrink the fitted hand. `calibrated_targets` maps each target
mask through the edge profile that the model's own soft silhouette shows around its own hard
contour, so the residual is zero at the right posture. `REFERENCE_SIZE` scales silhouette
residuals to pixels of a 64 x 64 image whatever the resolution; `pool_masks` area-averages masks
to a coarser stage.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.camera import Camera
from jaxhand.compilation_cache import cacheable_jit, on_device
from jaxhand.silhouette import soft_silhouette

__all__ = [
    "REFERENCE_SIZE", "HARD_SIGMA", "PROFILE_CENTRES", "pool_masks", "model_silhouettes", "signed_distance", "edge_profile",
    "calibrated_targets", "EdgeTargets", "edge_targets",
]

REFERENCE_SIZE = 64.0
"""Silhouette residuals are scaled to pixels of an image this many pixels on a side."""

HARD_SIGMA = 1e-3
"""[px²] A soft silhouette this sharp is the hard one to about 0.05 px."""

@eqx.filter_jit
def silhouette_iou(vertices, faces, cams, masks, valid, size):
    """IoU of the hard (sigma = HARD_SIGMA) silhouette with each target mask over its `valid`
    pixels (NaN where both are empty): one compilation per image size, whatever the fit's
    schedule."""
    pred = soft_silhouette(vertices, faces, cams, size=size, sigma=HARD_SIGMA) >= 0.5
    target = masks >= 0.5
    inter = jnp.sum(pred & target & valid, axis=(-2, -1))
    union = jnp.sum((pred | target) & valid, axis=(-2, -1))
    return jnp.where(union > 0, inter / jnp.maximum(union, 1), jnp.nan)


def pool_masks(masks, size):
    """Area-average (C, H, W) masks to (C, h, w) (H, W multiples of h, w)."""
    c, big_h, big_w = masks.shape
    h, w = size
    if (h, w) == (big_h, big_w):
        return masks
    return masks.reshape(c, h, big_h // h, w, big_w // w).mean(axis=(2, 4))


@cacheable_jit
def _soft_and_hard(vertices, faces, cams, size, sigma, max_pairs):
    if max_pairs is not None:
        # one kernel for both images (a loop of two over sigma): half the program to compile; the
        # sharp image needs fewer pairs than the soft one
        sigmas = jnp.stack([jnp.asarray(sigma, vertices.dtype), jnp.asarray(HARD_SIGMA, vertices.dtype)])
        both = jax.lax.map(lambda s: soft_silhouette(vertices, faces, cams, size=size, sigma=s, max_pairs=max_pairs), sigmas)
        return both[0], both[1] >= 0.5
    soft = soft_silhouette(vertices, faces, cams, size=size, sigma=sigma, max_pairs=max_pairs)
    hard = soft_silhouette(vertices, faces, cams, size=size, sigma=HARD_SIGMA) >= 0.5
    return soft, hard


def model_silhouettes(vertices, faces, cams: Camera, size, sigma, max_pairs, *, on_canvas: bool = False):
    """The model's soft silhouettes at `sigma` and its hard ones (``HARD_SIGMA``, >= 0.5), as
    NumPy arrays (..., C, h, w) for `size` (h, w); with `on_canvas`, `cams` hold a stage's
    intrinsics on a canvas of their own size (`jaxhand.fitting.silhouette_solver.stage_cameras`),
    the images are rendered there with `sigma` traced (one program for every stage) and cropped."""
    if on_canvas:
        canvas = (cams.height, cams.width)
        soft, hard = _soft_and_hard(vertices, faces, cams, canvas, on_device(sigma, vertices.dtype), max_pairs)
        return np.asarray(soft)[..., : size[0], : size[1]], np.asarray(hard)[..., : size[0], : size[1]]
    soft, hard = _soft_and_hard(vertices, faces, cams, size, sigma, max_pairs)
    return np.asarray(soft), np.asarray(hard)


_PROFILE_BINS = np.arange(-6.0, 6.0 + 1e-9, 0.25)  # signed distance bins [px]
PROFILE_CENTRES = 0.5 * (_PROFILE_BINS[1:] + _PROFILE_BINS[:-1])
"""[px] The signed distances at which `edge_profile` measures the soft silhouette."""


def signed_distance(mask: np.ndarray) -> np.ndarray:
    """Signed distance [px] of each pixel centre to a hard mask's contour (< 0 inside)."""
    from scipy.ndimage import distance_transform_edt

    if not mask.any():
        return np.full(mask.shape, np.inf)
    if mask.all():
        return np.full(mask.shape, -np.inf)
    outside = distance_transform_edt(~mask) - 0.5
    inside = distance_transform_edt(mask) - 0.5
    return np.where(mask, -inside, outside)


def edge_profile(soft: np.ndarray, hard: np.ndarray, sigma: float):
    """The mean soft silhouette as a function of the signed distance to the hard contour:
    ``(bin centres, means)``; bins with no pixel take a single edge's ``sigmoid(-x|x|/sigma)``."""
    sd = signed_distance(hard)
    centres = PROFILE_CENTRES
    means = 1.0 / (1.0 + np.exp(centres * np.abs(centres) / sigma))
    which = np.digitize(sd.ravel(), _PROFILE_BINS) - 1
    ok = (which >= 0) & (which < len(centres))
    counts = np.bincount(which[ok], minlength=len(centres))
    sums = np.bincount(which[ok], weights=soft.ravel()[ok], minlength=len(centres))
    have = counts >= 3
    means = np.where(have, sums / np.maximum(counts, 1), means)
    return centres, means


def calibrated_targets(vertices, faces, cams: Camera, masks, size, sigma, max_pairs, *, on_canvas: bool = False):
    """Soft targets (..., C, h, w) for masks (..., C, H, W): each target mask's signed distance
    mapped through the edge profile that the soft silhouette of `vertices` (..., V, 3) shows
    around its own hard contour (per image).

    The soft silhouette ``1 − Π(1 − D)`` of a fine mesh is dilated: many small faces near a
    contour pixel each add a little, so its 0.5 level lies up to a pixel outside the true
    contour at 64 px (IoU 0.86 with the rasterizer even at sigma = 0.1). Comparing it with the
    hard mask would shrink the fitted hand. The profile, measured on the model's own rendering
    at the current estimate (never on the truth), makes the residual zero-mean at the right
    posture; adding the model's own departure from the profile (``soft − profile(sd_model)``)
    removes the fixed pattern of the mesh too, so the residual at the estimate is the profile
    of the target's contour minus that of the model's: exactly zero when they coincide.

    `on_canvas`: `cams` hold the stage's intrinsics on a canvas of their own size
    (`jaxhand.fitting.silhouette_solver.stage_cameras`); the model is rendered there, with
    `sigma` traced (one program for every stage), and cropped to `size`.
    """
    parts = edge_targets(vertices, faces, cams, masks, size, sigma, max_pairs, on_canvas=on_canvas)
    return on_device(parts.base, vertices.dtype)


class EdgeTargets(NamedTuple):
    """`calibrated_targets` in parts, so that a fit can move each target's contour by an edge
    offset ``d`` [px of the targets' (h, w)] per image (``d > 0``: the mask is read as drawn
    ``d`` pixels outside the hand's true outline, as a dilated mask is).

    At ``d = 0`` the target is `calibrated_targets`' own, ``base``. The offset moves it along a
    smooth edge, a logistic ``L(x) = 1 / (1 + exp((x − centre) / width))`` fitted to the
    model's edge profile: ``base + L(distance + d) − L(distance)``. The profile measured in
    0.25 px bins is too rough for this (a digital mask's distances come in steps, so every edge
    pixel crosses the same bins together, and the fit's loss in ``d`` turns saw-toothed).

    **Fields:** `base` (..., C, h, w) the calibrated targets; `distance` (..., C, h, w) the
    target mask's signed distance [px] (< 0 inside, clipped to ±`PROFILE_CENTRES`' reach);
    `edge` (..., C, 2) the logistic's ``(centre, width)`` [px].
    """

    base: np.ndarray
    distance: np.ndarray
    edge: np.ndarray

    def targets(self, offset):
        """The soft targets at edge offsets `offset` (..., C) [px] (NumPy, or JAX: differentiable)."""
        xp = jnp if isinstance(offset, jax.Array) else np
        d = xp.asarray(offset)[..., None, None]
        centre, width = (xp.asarray(self.edge)[..., k, None, None] for k in (0, 1))
        logistic = lambda x: 0.5 - 0.5 * xp.tanh(0.5 * (x - centre) / width)
        dist = xp.asarray(self.distance)
        return xp.asarray(self.base) + logistic(dist + d) - logistic(dist)


EDGE_MIN_WIDTH = 0.05
"""[px] The narrowest logistic `_logistic_edge` fits to an edge profile."""


def _logistic(x, centre, width):
    return 0.5 - 0.5 * np.tanh(0.5 * (x - centre) / width)


def _logistic_edge(profile: np.ndarray, sigma: float, max_steps: int = 200) -> tuple[float, float]:
    """``(centre, width)`` [px] of the logistic closest to an edge profile: least squares on
    `PROFILE_CENTRES` with ``width >= EDGE_MIN_WIDTH``, from centre 0 and width ``sqrt(sigma)/2``.

    Levenberg-Marquardt on the two parameters, the width held at its bound when a step would
    cross it. It finds the minimum ``scipy.optimize.curve_fit`` finds (within 1e-4 px; checked
    in the tests), in a quarter of its time and without importing ``scipy.optimize``, which
    took a second of a fresh process's first silhouette fit."""
    x, p = PROFILE_CENTRES, np.asarray(profile, np.float64)
    c, w = 0.0, max(math.sqrt(sigma) / 2, EDGE_MIN_WIDTH)
    r = _logistic(x, c, w) - p
    cost, damping = r @ r, 1e-3
    for _ in range(max_steps):
        level = _logistic(x, c, w)
        dc = level * (1.0 - level) / w  # d level / d centre; d level / d width = dc (x - c) / w
        jac = np.stack([dc, dc * (x - c) / w], axis=1)
        a, b = jac.T @ jac, jac.T @ r
        while True:  # raise the damping until the step lowers the cost
            step = np.linalg.solve(a + damping * np.diag(np.diag(a)), -b)
            c_new, w_new = c + step[0], max(w + step[1], EDGE_MIN_WIDTH)
            r_new = _logistic(x, c_new, w_new) - p
            if r_new @ r_new < cost:
                damping = max(damping / 3.0, 1e-12)
                break
            damping *= 4.0
            if damping > 1e12:  # no step lowers the cost: a minimum (on the bound or not)
                return float(c), float(w)
        settled = cost - r_new @ r_new <= 1e-15 * cost or max(abs(c_new - c), abs(w_new - w)) < 1e-12
        c, w, r, cost = c_new, w_new, r_new, r_new @ r_new
        if settled:
            break
    return float(c), float(w)


def edge_targets(vertices, faces, cams: Camera, masks, size, sigma, max_pairs, *, on_canvas: bool = False) -> EdgeTargets:
    """`calibrated_targets`' parts (`EdgeTargets`; same arguments)."""
    soft, hard = model_silhouettes(vertices, faces, cams, size, sigma, max_pairs, on_canvas=on_canvas)
    big = np.asarray(masks)
    lead = big.shape[:-2]
    target = pool_masks(big.reshape((-1,) + big.shape[-2:]).astype(np.float64), size) >= 0.5
    soft = soft.reshape(target.shape)
    hard = hard.reshape(target.shape)
    base = np.empty(target.shape)
    distance = np.empty(target.shape)
    edge = np.empty((target.shape[0], 2))
    for k in range(target.shape[0]):
        centres, means = edge_profile(soft[k], hard[k], sigma)
        distance[k] = np.clip(signed_distance(target[k]), centres[0], centres[-1])
        sd_model = np.clip(signed_distance(hard[k]), centres[0], centres[-1])
        # the profile of the target's contour, plus the model's own departure from its profile
        # (a fixed pattern of the mesh that cancels to first order near the estimate)
        base[k] = np.interp(distance[k], centres, means) + soft[k] - np.interp(sd_model, centres, means)
        edge[k] = _logistic_edge(means, float(sigma))
    shape = lead + tuple(size)
    return EdgeTargets(base.reshape(shape), distance.reshape(shape), edge.reshape(lead + (2,)))
