"""Linear-blend skinning: carry a `Surface`'s rest vertices to a posture.

Each posed vertex is the weighted sum of its rest position moved rigidly by every joint frame's
skinning transform (`kinematics.skinning_transforms`: posed @ inverse(rest)),

    v'_i = sum_j w_ij (R_j v_i + t_j) = v_i + sum_j w_ij ((R_j - I) v_i + t_j)

(the second form, used here, relies on the rows of w summing to 1).

The sum is computed as one matrix product: with x_i = (v_i, 1), the per-vertex features
X_i,(j,b) = w_ij x_ib (V x 80) are contracted against the 3x4 parts of all transforms at once
(80 x 3 per posture), so a batch of postures is a single (V, 80) @ (80, 3 * batch) GEMM, and its
gradient two more. No per-vertex 4x4 matrices are formed.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_finite
from .surface import NUM_FRAMES, Surface

__all__ = ["skin", "blend_features"]


def blend_features(surface: Surface) -> Float[Array, "V 80"]:
    """The (V, 80) matrix X with X[i, 4 j + b] = weights[i, j] * (vertices[i], 1)[b].

    `skin(surface, T)` equals `vertices + X @ D` with `D = (T[..., :3, :] - I)` laid out as
    `D.swapaxes(-1, -2).reshape(*batch, 80, 3)`.
    """
    v = surface.vertices
    vh = jnp.concatenate([v, jnp.ones_like(v[:, :1])], axis=-1)  # (V, 4)
    w = surface.weights.astype(vh.dtype)
    return (w[:, :, None] * vh[:, None, :]).reshape(v.shape[0], NUM_FRAMES * 4)


def skin(surface: Surface, transforms: Float[ArrayLike, "*batch 20 4 4"]) -> Float[Array, "*batch V 3"]:
    """Linear-blend skinning of `surface` by per-joint skinning transforms.

    Pure and differentiable in the surface (vertices, weights) and the transforms; jit and vmap
    freely. Leading batch axes of `transforms` give a batch of posed meshes of the same surface.
    Computed as ``v + sum_j w_j (T_j - I) v``, which equals ``sum_j w_j T_j v`` when the weight
    rows sum to 1 (as `Surface` checks; if you optimize weights, normalize them, e.g. by a
    softmax) and gives the rest vertices back exactly for identity transforms.

    **Arguments:**

    - `surface`: the rest `Surface` (vertices `(V, 3)` [m], weights `(V, 20)`).
    - `transforms`: `(*batch, 20, 4, 4)` skinning transform of each joint frame, the world
      transform that carries a point rigidly attached to joint j at rest to its posed place
      (posed @ inverse(rest), `kinematics.skinning_transforms`). Only the top 3x4 block is used;
      the bottom row is assumed to be (0, 0, 0, 1).

    **Returns:** `(*batch, V, 3)` posed vertex positions [m] in the world frame.

    **Raises:** `ValueError` for a wrong shape (while tracing) or NaN/inf transforms (under jit
    too, `eqx.error_if`); the surface's own values are checked when it is built.
    """
    transforms = jnp.asarray(transforms)
    if transforms.ndim < 3 or transforms.shape[-3:] != (NUM_FRAMES, 4, 4):
        raise ValueError(
            f"transforms must have shape (*batch, {NUM_FRAMES}, 4, 4), got {transforms.shape}"
        )
    batch = transforms.shape[:-3]
    transforms = check_finite("transforms", transforms)
    dtype = jnp.result_type(surface.vertices.dtype, surface.weights.dtype, transforms.dtype)
    x = blend_features(surface).astype(dtype)  # (V, 80)
    # (*batch, 20, 3, 4) -> (*batch, 20, 4, 3) -> (*batch, 80, 3): row 4j+b, column a = T_j[a, b]
    # Blend the displacement T_j - I rather than T_j: identity transforms then give the rest
    # vertices back bit for bit (weights summing to 1 only up to rounding no longer matter),
    # and near-rest postures lose no precision.
    t = transforms[..., :3, :].astype(dtype) - jnp.eye(3, 4, dtype=dtype)
    t = jnp.swapaxes(t, -1, -2)
    t = t.reshape(batch + (NUM_FRAMES * 4, 3))
    # One GEMM for the whole batch, (V, 80) @ (80, prod(batch) * 3); XLA lays it out itself
    # (measured faster than an explicit reshape to a 2-D right-hand side).
    return surface.vertices.astype(dtype) + jnp.einsum("vk,...ka->...va", x, t)
