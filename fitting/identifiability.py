"""What the data of a fit determine: rank, conditioning and standard errors (Gauss–Newton).

The residual Jacobian J (n×p at the solution; the compressed one where the fit compressed its
residuals, which has the same ``JᵀJ``) is factorised by QR and an SVD of its R factor,
``J = U S Vᵀ`` (never through ``JᵀJ``, whose rounding would hide directions that J determines
to ``sqrt(eps)``). Its numerical rank
counts the singular values above ``s_max · max(n, p) · eps`` (NumPy's ``matrix_rank`` rule);
the directions below are not determined by the data at all. The covariance of the determined
directions is ``σ² V S⁻² Vᵀ`` (σ the angle noise: given, or estimated as
``sqrt(Σr² / (n_residuals − rank))``), mapped to the physical parameters.

A fit is **identifiable** when it has more residuals than free parameters and J has full
column rank. A parameter with a component in J's null space is *undetermined*: its standard
error is infinite and it is flagged, whatever the noise (noise-free data of an
under-determined problem fit exactly, so a noise estimate alone would call them exact).
Without a noise estimate (no more residuals than the rank) the standard errors are NaN and
flagged too: nothing is ever reported as well determined over a NaN.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int


@runtime_checkable
class ParameterMap(Protocol):
    """What the report needs of a fit's parametrisation (a `DynamicsParametrisation`, or the
    log-parameters of `fit_dynamics_silhouettes`): the free parameters ``y`` (p,) and the
    physical parameters they map to."""

    names: tuple[str, ...]

    @property
    def n_params(self) -> int: ...

    def physical_map(self, y: Float[ArrayLike, " p"]) -> Float[Array, "q p"]: ...


class Identifiability(eqx.Module):
    """How well each fitted parameter is determined by the data (module docstring).

    Where a coupling is strong, K and W share the diagonal of ``K + AᵀWA`` and a stiffness
    alone is poorly determined: its standard error is large and it correlates strongly with a
    gain; both show here.

    **Fields** (q physical parameters, named in `names`):

    - `names`: static, ``"K[I2x]"``, ``"W[I3x-I4x]"``, ``"slope[I3x-I4x]"``, ``"c[...]"``,
      ``"rest[...]"``.
    - `std_error`: (q,) standard errors: *relative* for K and W (of their logs), absolute for
      slopes (dimensionless), offsets c and rest angles [rad]. Parameters held by the gauge
      are reported relative to the gauge. ``inf`` where undetermined, NaN where σ is unknown.
    - `std_error_per_noise`: (q,) the same per radian of angle noise (independent of the
      data's noise; useful for noise-free data).
    - `undetermined`: (q,) bool, the parameter has a component in the Jacobian's null space.
    - `poorly_determined`: (q,) bool, undetermined or ``not (std_error <= threshold)``.
    - `max_correlation`: (q,) largest absolute correlation with another parameter (for an
      undetermined one: the largest overlap of their null-space components).
    - `correlated_with`: (q,) index (into `names`) of that parameter.
    - `noise_std`: () σ used [rad] (NaN when it cannot be estimated).
    - `threshold`: () the flagging threshold.
    - `rank`: () numerical rank of the Jacobian; `n_params`: () free parameters p.
    - `n_residuals`: () residual entries (observed, not driven angles).
    - `condition`: () ``s_max / s_min`` of the Jacobian (inf when rank deficient).
    - `identifiable`: () bool, ``n_residuals > n_params`` and ``rank == n_params``.
    - `residual_unit`: static, the residuals' unit (``"rad"`` for angle fits; silhouette fits
      report in their own scaled pixel units).
    """

    std_error: Float[Array, " q"]
    std_error_per_noise: Float[Array, " q"]
    undetermined: Bool[Array, " q"]
    poorly_determined: Bool[Array, " q"]
    max_correlation: Float[Array, " q"]
    correlated_with: Int[Array, " q"]
    noise_std: Float[Array, ""]
    threshold: Float[Array, ""]
    rank: Int[Array, ""]
    n_params: Int[Array, ""]
    n_residuals: Int[Array, ""]
    condition: Float[Array, ""]
    identifiable: Bool[Array, ""]
    names: tuple[str, ...] = eqx.field(static=True)
    residual_unit: str = eqx.field(static=True, default="rad")

    def _one_subject(self, what: str) -> None:
        if np.ndim(self.rank) != 0:  # NumPy's 'truth value of an array' or 'only length-1 arrays' before
            raise ValueError(
                f"Identifiability.{what}: expected the report of one subject, got a batch of shape {np.shape(self.rank)} "
                "(from fit_dynamics_batch); take one, e.g. jax.tree.map(lambda x: x[i], report)"
            )

    def flagged(self) -> list[str]:
        """Names of the poorly determined parameters (one subject)."""
        self._one_subject("flagged")
        return [n for n, bad in zip(self.names, np.asarray(self.poorly_determined)) if bad]

    def worst(self, prefix: str = "") -> tuple[str, float]:
        """The parameter (optionally of one kind, e.g. ``"K["``) with the largest standard
        error (NaN counts as largest)."""
        self._one_subject("worst")
        se = np.nan_to_num(np.asarray(self.std_error, float), nan=np.inf)
        idx = [i for i, n in enumerate(self.names) if n.startswith(prefix)]
        if not idx:  # Python's 'max() arg is an empty sequence' before
            kinds = sorted({n.split("[")[0] + "[" for n in self.names})
            raise ValueError(f"prefix: no parameter name starts with {prefix!r}; the names start with one of {kinds}")
        i = max(idx, key=lambda j: se[j])
        return self.names[i], float(np.asarray(self.std_error)[i])

    def summary(self) -> str:
        """A few lines for one subject: the verdict, σ, and every flagged parameter."""
        self._one_subject("summary")
        se, corr, partner = (np.asarray(x) for x in (self.std_error, self.max_correlation, self.correlated_with))
        undet = np.asarray(self.undetermined)
        n_res, p, rank = int(self.n_residuals), int(self.n_params), int(self.rank)
        if bool(self.identifiable):
            head = f"identifiable: {n_res} residuals, {p} free parameters, Jacobian rank {rank}, condition {float(self.condition):.3g}"
        else:
            why = f"{n_res} residuals for {p} free parameters" if n_res <= p else f"Jacobian rank {rank} of {p}"
            head = f"NOT IDENTIFIABLE ({why}): {int(undet.sum())} of {len(self.names)} parameters undetermined by the data"
        sigma = float(self.noise_std)
        value = f"{np.rad2deg(sigma):.3g} deg" if self.residual_unit == "rad" else f"{sigma:.3g} ({self.residual_unit})"
        noise = f"noise σ = {value}" if np.isfinite(sigma) else "noise σ cannot be estimated (no more residuals than the rank)"
        lines = [head, f"{noise}; flagged (undetermined, or std error > {float(self.threshold):g}):"]
        for i in np.flatnonzero(np.asarray(self.poorly_determined)):
            what = "undetermined" if undet[i] else f"std error {se[i]:.3g}"
            with_ = f", correlation {corr[i]:+.2f} with {self.names[partner[i]]}" if corr[i] >= 0.005 and partner[i] != i else ""
            lines.append(f"  {self.names[i]}: {what}{with_}")
        if len(lines) == 2:
            lines.append("  none")
        return "\n".join(lines)


def identifiability(
    parametrisation: ParameterMap,
    y: Float[ArrayLike, " p"],
    jacobian: Float[ArrayLike, "n p"],
    residuals: Float[ArrayLike, "..."],
    n_residuals: Int[ArrayLike, ""],
    noise_std: Float[ArrayLike, ""] | None,
    threshold: Float[ArrayLike, ""],
    residual_unit: str = "rad",
) -> Identifiability:
    """The report for a fit at ``y`` (works under jit and vmap).

    **Arguments:**

    - `parametrisation`: the fit's `DynamicsParametrisation` (any `ParameterMap`).
    - `y`: (p,) the solution; `jacobian`: (n, p) the residual Jacobian there.
    - `residuals`: the data's residuals at ``y`` [rad] (any shape; unused entries 0).
    - `n_residuals`: () how many residual entries are data (observed and not driven).
    - `noise_std`: () angle noise [rad], or None to estimate it.
    - `residual_unit`: the residuals' unit, for `Identifiability.summary` (default radians).
    - `threshold`: () standard error above which a parameter is flagged.

    **Returns:** an `Identifiability`.
    """
    y, jacobian = jnp.asarray(y), jnp.asarray(jacobian)
    dtype = y.dtype
    eps = jnp.finfo(dtype).eps
    p = parametrisation.n_params
    rank_tol = max(jacobian.shape) * eps
    if jacobian.shape[0] < p:  # fewer residuals than parameters: the missing rows are null directions
        jacobian = jnp.concatenate([jacobian, jnp.zeros((p - jacobian.shape[0], p), dtype)])
    # J = QR first: R (p×p) has J's singular values and right vectors, and the SVD of the
    # small factor costs about half that of the tall J on CPU
    _, s, vh = jnp.linalg.svd(jnp.linalg.qr(jacobian, mode="r"))
    s_max = s[0]
    null = s <= s_max * rank_tol  # all of them when J = 0
    rank = jnp.sum(~null)
    inv_s2 = jnp.where(null, 0.0, 1.0 / jnp.where(null, 1.0, s) ** 2)
    pv = parametrisation.physical_map(y) @ vh.T  # (q, p): physical parameters along each direction
    cov = (pv * inv_s2) @ pv.T
    total = jnp.sum(pv**2, axis=1)
    in_null = jnp.sum(jnp.where(null, pv**2, 0.0), axis=1)
    undetermined = in_null > jnp.sqrt(eps) * total
    se_unit = jnp.where(undetermined, jnp.inf, jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0)))

    dof = n_residuals - rank
    estimated = jnp.where(dof > 0, jnp.sqrt(jnp.sum(residuals**2) / jnp.maximum(dof, 1)), jnp.nan)
    sigma = estimated if noise_std is None else jnp.asarray(noise_std, dtype)
    se = jnp.where(undetermined, jnp.inf, sigma * se_unit)

    # correlations: of the covariance between determined parameters, of the null-space
    # components between undetermined ones
    safe = jnp.where(undetermined, 1.0, se_unit)
    corr_range = jnp.abs(cov) / (safe[:, None] * safe[None, :])
    pn = jnp.where(null[None, :], pv, 0.0)
    norm = jnp.sqrt(jnp.maximum(jnp.sum(pn**2, axis=1), jnp.finfo(dtype).tiny))
    corr_null = jnp.abs(pn @ pn.T) / (norm[:, None] * norm[None, :])
    both = undetermined[:, None] & undetermined[None, :]
    neither = ~undetermined[:, None] & ~undetermined[None, :]
    corr = jnp.where(both, corr_null, jnp.where(neither, corr_range, 0.0))
    corr = jnp.where(jnp.eye(len(se), dtype=bool) | ~jnp.isfinite(corr), 0.0, corr)

    condition = jnp.where(null[-1], jnp.inf, s_max / jnp.where(null[-1], 1.0, s[-1]))
    threshold = jnp.asarray(threshold, dtype)
    return Identifiability(
        std_error=se,
        std_error_per_noise=se_unit,
        undetermined=undetermined,
        poorly_determined=undetermined | ~(se <= threshold),
        max_correlation=jnp.max(corr, axis=1),
        correlated_with=jnp.argmax(corr, axis=1),
        noise_std=sigma,
        threshold=threshold,
        rank=rank,
        n_params=jnp.asarray(p),
        n_residuals=jnp.asarray(n_residuals),
        condition=condition,
        identifiable=(n_residuals > p) & (rank == p),
        names=parametrisation.names,
        residual_unit=residual_unit,
    )
