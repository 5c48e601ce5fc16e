"""Joint angles through a smooth bounded map, so that every iterate of a fit respects the limits.

``θ_i = lower_i + (upper_i − lower_i) · (1 − cos u_i) / 2`` where both bounds are finite (see
`bounded_angles` for why not a sigmoid), a softplus for one-sided bounds, ``θ_i = u_i`` for
unbounded DOF.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from jaxhand._checks import array_module
from jaxhand.compilation_cache import on_device
from jaxhand.hand import Hand
from jaxhand.skeleton import N_DOF

__all__ = ["joint_bounds", "bounded_angles", "unbounded_angles"]


def joint_bounds(hand: Hand, dtype) -> tuple[Float[Array, "25"], Float[Array, "25"]]:
    """The hand's ``(lower, upper)`` joint limits [rad] in `dtype` (infinite where it has none)."""
    if hand.limits is None:
        inf = jnp.full(N_DOF, jnp.inf, dtype)
        return -inf, inf
    lower, upper = hand.limits.lower, hand.limits.upper
    if array_module(lower, upper) is np:  # on the host: an eager cast compiles a program
        return on_device(lower, dtype), on_device(upper, dtype)
    return lower.astype(dtype), upper.astype(dtype)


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
    the map's derivative is not zero (a fit started exactly on a bound would not move it).
    Concrete inputs are computed on the host (no eager op compiles).

    Raises `ValueError` for a `margin` outside (0, 0.5) (NaN or 0.5 and above clipped every
    angle to one value or NaN, 0 left it on the bound)."""
    if not 0 < margin < 0.5:
        raise ValueError(f"margin: expected a fraction in (0, 0.5), got {margin!r}")
    xp = array_module(theta, lower, upper)
    theta, lower, upper = xp.asarray(theta), xp.asarray(lower), xp.asarray(upper)
    both = xp.isfinite(lower) & xp.isfinite(upper)
    lo = xp.where(xp.isfinite(lower), lower, 0.0)
    hi = xp.where(xp.isfinite(upper), upper, 0.0)
    span = xp.where(both & (hi > lo), hi - lo, 1.0)
    s = xp.clip((theta - lo) / span, margin, 1.0 - margin)
    two = xp.arccos(1.0 - 2.0 * s)
    # softplus^-1(x) = log(expm1(x)) for x > 0 (an unselected branch may overflow to inf)
    above = xp.maximum(theta - lo, margin)
    below = xp.maximum(hi - theta, margin)
    with np.errstate(over="ignore"):
        lo_only = xp.log(xp.expm1(above))
        hi_only = -xp.log(xp.expm1(below))
    out = xp.where(
        both,
        two,
        xp.where(xp.isfinite(lower) & ~xp.isfinite(upper), lo_only, xp.where(~xp.isfinite(lower) & xp.isfinite(upper), hi_only, theta)),
    )
    return on_device(out)  # copied from the host, or the traced value as it is

