"""Joint angles through a smooth bounded map, so that every iterate of a fit respects the limits.

``θ_i = lower_i + (upper_i − lower_i) · (1 − cos u_i) / 2`` where both bounds are finite (see
`bounded_angles` for why not a sigmoid), a softplus for one-sided bounds, ``θ_i = u_i`` for
unbounded DOF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from jaxhand.hand import Hand
from jaxhand.skeleton import N_DOF

__all__ = ["joint_bounds", "bounded_angles", "unbounded_angles"]


def joint_bounds(hand: Hand, dtype) -> tuple[Float[Array, "25"], Float[Array, "25"]]:
    """The hand's ``(lower, upper)`` joint limits [rad] in `dtype` (infinite where it has none)."""
    if hand.limits is None:
        inf = jnp.full(N_DOF, jnp.inf, dtype)
        return -inf, inf
    return hand.limits.lower.astype(dtype), hand.limits.upper.astype(dtype)


def bounded_angles(u: Float[ArrayLike, "*batch 25"], lower: Float[ArrayLike, "25"], upper: Float[ArrayLike, "25"]) -> Float[Array, "*batch 25"]:
    """``lower + (upper − lower) · (1 − cos u) / 2`` where both bounds are finite, ``u`` where
    neither is (a one-sided bound: ``bound ± softplus(±u)``). [rad]

    Smooth, periodic (it reflects at the bounds), and unlike a sigmoid it *reaches* each bound
    at a finite ``u`` (0 or π) where its derivative vanishes, so a posture on a limit (the rest
    posture lies on the PIP and DIP lower bounds) is a regular stationary point that
    Gauss–Newton approaches geometrically with shrinking steps (a sigmoid would send ``u`` to
    infinity and never meet the step tolerance)."""
    both = jnp.isfinite(lower) & jnp.isfinite(upper)
    lo_only = jnp.isfinite(lower) & ~jnp.isfinite(upper)
    hi_only = ~jnp.isfinite(lower) & jnp.isfinite(upper)
    lo = jnp.where(jnp.isfinite(lower), lower, 0.0)
    hi = jnp.where(jnp.isfinite(upper), upper, 0.0)
    two = lo + (hi - lo) * (0.5 - 0.5 * jnp.cos(u))
    return jnp.where(both, two, jnp.where(lo_only, lo + jax.nn.softplus(u), jnp.where(hi_only, hi - jax.nn.softplus(-u), u)))


def unbounded_angles(
    theta: Float[ArrayLike, "*batch 25"], lower: Float[ArrayLike, "25"], upper: Float[ArrayLike, "25"], margin: float = 0.01
) -> Float[Array, "*batch 25"]:
    """The inverse of `bounded_angles` (``u`` in [0, π]); angles on or outside a bound are first
    moved `margin` (a fraction of the range, or radians for one-sided bounds) inside it, where
    the map's derivative is not zero (a fit started exactly on a bound would not move it)."""
    both = jnp.isfinite(lower) & jnp.isfinite(upper)
    lo = jnp.where(jnp.isfinite(lower), lower, 0.0)
    hi = jnp.where(jnp.isfinite(upper), upper, 0.0)
    span = jnp.where(both & (hi > lo), hi - lo, 1.0)
    s = jnp.clip((theta - lo) / span, margin, 1.0 - margin)
    two = jnp.arccos(1.0 - 2.0 * s)
    # softplus^-1(x) = log(expm1(x)) for x > 0
    above = jnp.maximum(theta - lo, margin)
    below = jnp.maximum(hi - theta, margin)
    lo_only = jnp.log(jnp.expm1(above))
    hi_only = -jnp.log(jnp.expm1(below))
    return jnp.where(
        both,
        two,
        jnp.where(jnp.isfinite(lower) & ~jnp.isfinite(upper), lo_only, jnp.where(~jnp.isfinite(lower) & jnp.isfinite(upper), hi_only, theta)),
    )

