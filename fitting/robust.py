"""Robust losses for keypoint fits, used by iterative reweighting.

Each landmark's residual ``r`` (a 2-vector in pixels, a 3-vector in metres) is first divided by
its noise level σ; its squared norm ``s = |r/σ|²`` then enters the objective through ``ρ(s)``:

- ``"l2"``: ``ρ(s) = s`` (Gaussian noise: a wrong landmark pulls in proportion to its error);
- ``"cauchy"``: ``ρ(s) = c² log(1 + s/c²)`` (Cauchy/Lorentzian: the pull of a landmark peaks
  at ``|r| = c σ`` and then decays like ``1/|r|``);
- ``"geman-mcclure"``: ``ρ(s) = s c² / (s + c²)`` (bounded: a far landmark's pull decays like
  ``1/|r|³``; stronger rejection, a less convex objective).

The fit minimises ``½ Σ ρ(s_l) + E(θ)/T + ...`` by Gauss-Newton with the weights
``ρ'(s_l)`` of the current residuals (iteratively reweighted least squares: Holland and
Welsch 1977; the Gauss-Newton step with these weights is the one of Triggs et al. 2000,
"Bundle adjustment - a modern synthesis", section 4.3, without the second-order correction).
Steps are accepted on the robust objective itself, so every accepted step lowers it.
``c`` is in units of the noise level (default `DEFAULT_SCALE`).
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = ["LOSSES", "DEFAULT_SCALE", "robust_rho", "robust_weight", "check_loss", "loss_index", "rho_and_weight"]

LOSSES: tuple[str, ...] = ("l2", "cauchy", "geman-mcclure")
DEFAULT_SCALE = 3.0
"""Default ``c``: landmarks further than about 3 noise levels from the model count less."""


def check_loss(loss: str) -> str:
    if loss not in LOSSES:
        raise ValueError(f"loss: expected one of {', '.join(map(repr, LOSSES))}, got {loss!r}")
    return loss


def robust_rho(loss: str, s: Float[ArrayLike, "*n"], c) -> Float[Array, "*n"]:
    """``ρ(s)`` of squared normalised residuals ``s >= 0`` (see the module docstring)."""
    s = jnp.asarray(s)  # the annotated return is a JAX array, for NumPy input too
    c2 = jnp.asarray(c, s.dtype) ** 2
    if loss == "l2":
        return s
    if loss == "cauchy":
        return c2 * jnp.log1p(s / c2)
    return s * c2 / (s + c2)


def robust_weight(loss: str, s: Float[ArrayLike, "*n"], c) -> Float[Array, "*n"]:
    """``ρ'(s)`` in [0, 1]: the weight of each landmark in the reweighted Gauss-Newton step."""
    s = jnp.asarray(s)
    c2 = jnp.asarray(c, s.dtype) ** 2
    if loss == "l2":
        return jnp.ones_like(s)
    if loss == "cauchy":
        return 1.0 / (1.0 + s / c2)
    return (c2 / (s + c2)) ** 2


def loss_index(loss: str) -> int:
    """The position of `loss` in `LOSSES` (for `rho_and_weight`, which takes it traced)."""
    return LOSSES.index(check_loss(loss))


def rho_and_weight(index, s: Float[ArrayLike, "*n"], c) -> tuple[Float[Array, "*n"], Float[Array, "*n"]]:
    """``(ρ(s), ρ'(s))`` of the loss ``LOSSES[index]``, with `index` a traced integer: one compiled
    program serves every loss (all three are a few elementwise operations)."""
    index = jnp.asarray(index)
    rho = jnp.stack([robust_rho(name, s, c) for name in LOSSES])
    weight = jnp.stack([robust_weight(name, s, c) for name in LOSSES])
    pick = lambda x: jnp.sum(jnp.where((jnp.arange(len(LOSSES)) == index).reshape((-1,) + (1,) * s.ndim), x, 0.0), axis=0)
    return pick(rho), pick(weight)
