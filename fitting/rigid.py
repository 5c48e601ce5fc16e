"""Rigid transforms for estimating a hand's root: the rotation exponential and weighted Kabsch.

`fit_pose` with ``root="estimate"`` starts the hand's rigid world transform in closed form
(`kabsch` on 3-D palm keypoints, `jaxhand.fitting.pnp.solve_pnp` on 2-D ones) and refines it by
local updates ``R ← exp([ω]×) R`` (`so3_exp`), so the rotation never passes through a singular
parametrisation: each step linearises at ω = 0.

Every function takes any leading batch shape.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["hat", "so3_exp", "rigid_matrix", "kabsch", "rotation_angle"]


def hat(w: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """The cross-product matrix ``[w]×`` (``[w]× v = w × v``)."""
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([zero, -z, y], -1), jnp.stack([z, zero, -x], -1), jnp.stack([-y, x, zero], -1)],
        axis=-2,
    )


def so3_exp(w: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3 3"]:
    """The rotation ``exp([w]×)`` by the angle ``|w|`` [rad] about ``w`` (Rodrigues).

    NaN-safe at and near ``w = 0``: below ``|w|² = 1e-6`` the coefficients ``sin θ / θ`` and
    ``(1 − cos θ) / θ²`` are their Taylor series (to θ⁴, exact to rounding in float64 and
    float32 there), and the square root is never taken of zero, so values and derivatives are
    finite everywhere."""
    th2 = jnp.sum(w * w, axis=-1)
    small = th2 < 1e-6
    safe = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(safe)
    a = jnp.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - jnp.cos(th)) / safe)
    k = hat(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def rigid_matrix(rotation: Float[ArrayLike, "*batch 3 3"], translation: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 4 4"]:
    """The (4, 4) transform ``[[R, t], [0, 1]]``."""
    top = jnp.concatenate([rotation, translation[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0.0, 0.0, 0.0, 1.0], rotation.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def kabsch(
    source: Float[ArrayLike, "*batch n 3"],
    target: Float[ArrayLike, "*batch n 3"],
    weights: Float[ArrayLike, "*batch n"],
    *,
    with_scale: bool = False,
) -> tuple[Float[Array, "*batch 3 3"], Float[Array, "*batch 3"], Float[Array, " *batch"]]:
    """The rigid (or similarity) transform that best maps `source` onto `target` in weighted
    least squares: ``target ≈ s R source + t`` (Kabsch 1976; Umeyama 1991 for the scale).

    **Arguments:**

    - `source`, `target`: (*batch, n, 3) corresponding points [m].
    - `weights`: (*batch, n) non-negative weights (0 drops a point, e.g. an unseen one).
    - `with_scale`: also estimate the scale ``s`` (else ``s = 1``).

    **Returns:** ``(R, t, s)``: (*batch, 3, 3) a proper rotation (det +1, the reflection is
    excluded), (*batch, 3) [m], (*batch,). With fewer than three non-collinear weighted
    points the rotation is not determined: an arbitrary proper rotation consistent with the
    points is returned (the caller checks the count).
    """
    w = weights / jnp.maximum(jnp.sum(weights, axis=-1, keepdims=True), jnp.finfo(source.dtype).tiny)
    mu_s = jnp.sum(w[..., None] * source, axis=-2)
    mu_t = jnp.sum(w[..., None] * target, axis=-2)
    xs = source - mu_s[..., None, :]
    xt = target - mu_t[..., None, :]
    cov = jnp.einsum("...n,...ni,...nj->...ij", w, xt, xs)  # Σ w (t − μt)(s − μs)ᵀ
    u, sv, vt = jnp.linalg.svd(cov)
    det = jnp.linalg.det(u @ vt)
    d = jnp.where(det < 0, -1.0, 1.0).astype(source.dtype)
    fix = jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d], axis=-1)
    rot = u @ (fix[..., :, None] * vt)
    if with_scale:
        var = jnp.sum(w * jnp.sum(xs * xs, axis=-1), axis=-1)
        s = jnp.sum(sv * fix, axis=-1) / jnp.maximum(var, jnp.finfo(source.dtype).tiny)
    else:
        s = jnp.ones(source.shape[:-2], source.dtype)
    t = mu_t - s[..., None] * jnp.einsum("...ij,...j->...i", rot, mu_s)
    return rot, t, s


def rotation_angle(a: Float[ArrayLike, "*batch 3 3"], b: Float[ArrayLike, "*batch 3 3"]) -> Float[Array, " *batch"]:
    """The angle [rad] of the rotation ``a bᵀ`` (the geodesic distance between two rotations),
    computed from the chord ``|a − b|`` so it is accurate near 0.

    Its derivative is finite everywhere: where the distance has no derivative (equal rotations,
    and rotations π apart) it is 0, a subgradient, instead of the NaN of ``√0`` and of
    ``arcsin``'s slope at 1."""
    sq = jnp.sum((a - b) ** 2, axis=(-2, -1))  # chord² = 8 sin²(θ/2)
    half = jnp.sqrt(jnp.where(sq > 0, sq, 1.0)) / (2.0 * jnp.sqrt(2.0))  # sin(θ/2) where sq > 0
    inside = (sq > 0) & (half < 1.0)
    angle = 2.0 * jnp.arcsin(jnp.where(inside, half, 0.0))
    return jnp.where(inside, angle, jnp.where(sq > 0, jnp.pi, 0.0).astype(angle.dtype))
