"""Observed postures and the model's residuals on them: the data of `fit_dynamics`.

A posture is the minimum of the hand's energy (paper eq. 7): free under known direct inputs τ̂
(`jaxhand.natural_posture`), or with some angles driven to known values
(`jaxhand.complete_posture`). `PostureData` holds the observations, `posture_residuals` the
model's misfit on the observed (not driven) angles, and `compress_postures` an equivalent,
smaller set of rows for fully observed postures under known inputs.

Limits are not modelled: drop (mask out) postures that touch a joint limit.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from jaxhand.compilation_cache import error_if
from jaxhand.dynamics import Dynamics
from jaxhand.equilibrium import complete_posture, natural_posture, weighted_natural_posture
from jaxhand.skeleton import DOF_NAMES, N_DOF


def _require_finite(name: str, x, where=None, where_txt=None):
    """`x`, raising if it holds NaN or inf (where `where`): a `ValueError` naming the first bad
    entry for concrete arrays, an `eqx.error_if` under jit."""
    bad = ~jnp.isfinite(x) if where is None else where & ~jnp.isfinite(x)
    if isinstance(x, jax.core.Tracer) or isinstance(bad, jax.core.Tracer):
        return error_if(x, jnp.any(bad), f"PostureData.{name} contains NaN or inf")
    bad = np.asarray(bad)
    if bad.any():
        idx = [int(i) for i in np.argwhere(bad)[0]]
        at = str(idx[0]) if len(idx) == 2 else str(tuple(idx[:-1]))
        if where_txt is None:
            where_txt = "" if where is None else f" where {'observed_mask' if name == 'theta' else 'known_mask'} is True"
        raise ValueError(
            f"PostureData.{name} contains NaN or inf{where_txt} ({int(bad.sum())} entries; the first at posture {at}, {DOF_NAMES[idx[-1]]})"
        )
    return x


class PostureData(eqx.Module):
    """Observed postures for `fit_dynamics`.

    Either postures under known direct inputs (`tau_hat`), or postures in which some angles
    were driven to known values (`known_mask`, `known_values`) and the others observed, or
    both at once. Leading axes before ``n`` (for `fit_dynamics_batch`: one per subject) are
    allowed; all arrays share them.

    **Fields:**

    - `tau_hat`: (..., n, 25) direct inputs [N·m], or None (zero inputs; then `known_mask`
      is needed). Must be finite.
    - `theta`: (..., n, 25) observed angles [rad]; entries not observed may be NaN (they are
      replaced by 0 and never used).
    - `observed_mask`: (..., n, 25) bool, True where `theta` was observed. Default:
      ``~isnan(theta)`` (an inf is refused: a corrupt value, not a missing one); where given,
      `theta` must be finite where it is True.
    - `known_mask`: optional (..., n, 25) bool, True where the angle was driven (known, held
      exactly by `complete_posture`); these entries are not residuals.
    - `known_values`: (..., n, 25) the driven angles [rad] (with `known_mask`; finite where
      `known_mask` is True, ignored elsewhere).

    Raises `ValueError` for arrays of different shapes, masks that are not boolean, or NaN/inf
    where a value is used (under jit: an `eqx.error_if` at run time).
    """

    tau_hat: Float[Array, "*subjects n 25"] | None
    theta: Float[Array, "*subjects n 25"]
    observed_mask: Bool[Array, "*subjects n 25"]
    known_mask: Bool[Array, "*subjects n 25"] | None
    known_values: Float[Array, "*subjects n 25"] | None

    def __init__(self, tau_hat, theta, observed_mask=None, known_mask=None, known_values=None):
        theta = jnp.asarray(theta)
        if theta.ndim < 2 or theta.shape[-1] != N_DOF:
            raise ValueError(f"PostureData.theta: expected shape (..., n, {N_DOF}), got {theta.shape}")
        if not jnp.issubdtype(theta.dtype, jnp.floating):
            theta = theta.astype(jnp.result_type(float))
        shape = theta.shape

        def same(name, x, want_bool):
            x = jnp.asarray(x)
            if x.shape != shape:
                raise ValueError(
                    f"PostureData.{name}: expected shape {shape} like theta (data arrays of different lengths?), got {x.shape}"
                )
            if want_bool and x.dtype != jnp.bool_:
                raise ValueError(f"PostureData.{name}: expected a boolean array, got dtype {x.dtype}")
            return x

        if observed_mask is None:  # NaN marks an angle not observed; an inf is a corrupt value
            observed_mask = ~jnp.isnan(theta)
            theta = _require_finite("theta", theta, observed_mask, " (inf; NaN marks an angle not observed)")
        else:
            observed_mask = same("observed_mask", observed_mask, True)
            theta = _require_finite("theta", theta, observed_mask)
        if (known_mask is None) != (known_values is None):
            raise ValueError("PostureData: known_mask and known_values must be given together")
        if tau_hat is None and known_mask is None:
            raise ValueError("PostureData: needs tau_hat (known inputs) or known_mask/known_values (driven angles)")
        if tau_hat is not None:
            tau_hat = _require_finite("tau_hat", same("tau_hat", tau_hat, False).astype(theta.dtype))
        if known_mask is not None:
            known_mask = same("known_mask", known_mask, True)
            known_values = same("known_values", known_values, False).astype(theta.dtype)
            known_values = jnp.where(known_mask, _require_finite("known_values", known_values, known_mask), 0.0)
            observed_mask = observed_mask & ~known_mask
        self.tau_hat = tau_hat
        self.theta = jnp.where(observed_mask, theta, 0.0)
        self.observed_mask = observed_mask
        self.known_mask = known_mask
        self.known_values = known_values

    @property
    def n_postures(self) -> int:
        return int(self.theta.shape[-2])

    @property
    def has_inputs(self) -> bool:
        """Whether any direct input is nonzero (concrete data only)."""
        return self.tau_hat is not None and bool(np.any(np.asarray(self.tau_hat) != 0))


def predict_postures(dyn: Dynamics, data: PostureData, *, sequential: bool = False) -> Float[Array, "n 25"]:
    """The model's postures for the inputs / driven angles of `data` (one subject) [rad]:
    `jaxhand.natural_posture` for known inputs, `jaxhand.complete_posture` where angles were
    driven. `sequential=True` completes one posture at a time (same numbers; see
    `fit_dynamics_batch` for why)."""
    if data.known_mask is None:
        return natural_posture(dyn, data.tau_hat)
    if not sequential:
        return complete_posture(dyn, data.known_mask, data.known_values, data.tau_hat)
    tau = jnp.zeros_like(data.known_values) if data.tau_hat is None else data.tau_hat
    return jax.lax.map(lambda a: complete_posture(dyn, *a), (data.known_mask, data.known_values, tau))


def posture_residuals(dyn: Dynamics, data: PostureData, *, sequential: bool = False) -> Float[Array, "n 25"]:
    """``θ_model − θ_observed`` [rad] where observed (and not driven), 0 elsewhere (one subject).

    Differentiable in every leaf of `dyn`, with the core's structured derivatives."""
    return jnp.where(data.observed_mask, predict_postures(dyn, data, sequential=sequential) - data.theta, 0.0)


def fitting_loss(dyn: Dynamics, data: PostureData) -> Float[Array, ""]:
    """``½ Σ residual²`` [rad²]: the objective of `fit_dynamics` (scipy's "cost")."""
    return 0.5 * jnp.sum(posture_residuals(dyn, data) ** 2)


class CompressedPostures(eqx.Module):
    """An equivalent, smaller residual for fully observed postures under known inputs.

    The residuals are ``r_n = L d_n`` with ``L = [H⁻¹, H⁻¹(AᵀWc + Kθ₀), −I]`` (25×51), linear
    in each posture's data row ``d_n = (τ̂_n, 1, θ_n)``. With ``D = QR`` (thin QR of the n×51
    data matrix), ``Σ_n |r_n|² = ‖R Lᵀ‖²_F`` at every parameter value, so the 51×25
    residuals ``L R_j`` (`compressed_residuals`) have the same loss, the same ``JᵀJ`` and the
    same ``Jᵀr`` as the n×25 ones, and Gauss–Newton / Levenberg–Marquardt take the same steps
    (to rounding) at about 51/n of the cost.

    **Fields:** the rows of R split as `tau_hat` (51, 25), `bias_weight` (51,), `theta` (51, 25).
    """

    tau_hat: Float[Array, "r 25"]
    bias_weight: Float[Array, " r"]
    theta: Float[Array, "r 25"]


def can_compress(data: PostureData) -> bool:
    """Whether `compress_postures` applies (concrete data): known inputs, nothing driven, every
    angle observed, and more than 51 postures (fewer rows would not be smaller)."""
    return (
        data.known_mask is None
        and data.tau_hat is not None
        and data.theta.shape[-2] > 2 * N_DOF + 1
        and bool(np.all(np.asarray(data.observed_mask)))
    )


def compress_postures(data: PostureData) -> CompressedPostures:
    """The thin-QR rows of `CompressedPostures` for one subject's fully observed data."""
    n = data.theta.shape[0]
    d = jnp.concatenate([data.tau_hat, jnp.ones((n, 1), data.theta.dtype), data.theta], axis=1)
    r = jnp.linalg.qr(d, mode="r")
    return CompressedPostures(r[:, :N_DOF], r[:, N_DOF], r[:, N_DOF + 1 :])


def compressed_residuals(dyn: Dynamics, rows: CompressedPostures) -> Float[Array, "r 25"]:
    """``H⁻¹(τ̂_R + q_R (AᵀWc + Kθ₀)) − θ_R``: the residual rows of `CompressedPostures`."""
    return weighted_natural_posture(dyn, rows.tau_hat, rows.bias_weight) - rows.theta
