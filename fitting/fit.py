"""End-to-end fitting of the hand's springs and couplings (K, W, optionally A and c) to postures.

The model is the paper's eq. (7): a posture is the minimum of
``E(θ) = ½θᵀKθ + ½(Aθ − c)ᵀW(Aθ − c) − τ̂ᵀθ``, either free (`natural_posture`, known direct
inputs τ̂) or with some angles driven to known values (`complete_posture`). `fit_dynamics`
minimises ``½ Σ (θ_model − θ_observed)²`` over the observed, not driven, angles with an optimistix
least-squares solver (Levenberg–Marquardt by default), differentiating through the posture
solve.

**Parametrisation.** ``K = exp(κ)``, ``W = exp(ω)`` (positive). With ``fit_coupling=True`` each
row of A is the unit normal ``(−sin φ_k, cos φ_k)`` on its pair (`coupling_row`'s convention,
slope ``tan φ_k``), so W alone carries the coupling's scale. With ``fit_offset=True`` c is free.

**Scale gauge.** Multiplying K, W and τ̂ by one factor leaves every posture unchanged. With known
nonzero inputs τ̂ the inputs fix the scale and there is no gauge (``gauge="none"``). With
driven angles and zero inputs only ratios are identifiable, and only within each set of DOF
joined by couplings (a connected component of the pair graph: H is block diagonal over them,
and each block has its own scale; a DOF without any coupling, like T1z or I1x in the default
model, is a component of its own whose K cannot be learnt without inputs at all).
``gauge="geometric_mean"`` (the default then) holds the geometric mean of K in every component
at its initial value; ``gauge="<DOF name>"`` holds that DOF's stiffness in its component (and
the geometric mean in the others). ``gauge="auto"`` picks ``"none"`` when the data hold any
nonzero input, else ``"geometric_mean"``.

**The posture model and its derivative.** The residual solves the same equations as
`jaxhand.equilibrium` (tested against it to rounding), through a Cholesky solve with a custom
JVP ``dθ = H⁻¹(db − dH θ)`` evaluated with the saved inverse (matrix products only).
Forward-mode Jacobians through ``jnp.linalg.cholesky``/``cho_solve``'s own rules run batched
triangular solves, which cost ~30x more on CPU, so the optimiser's Jacobian uses this one;
``implementation="core"`` differentiates through `natural_posture` /
`complete_posture` themselves instead (slower, same numbers). The default linear solver of the
Levenberg–Marquardt steps is ``lineax.Normal(lineax.Cholesky())`` (the p×p normal equations)
rather than QR of the (n·25)×p Jacobian, which XLA's CPU QR makes ~20x slower.

**Compressed residuals.** With known inputs, nothing driven, every angle observed and more than
51 postures (``implementation="fast"``), the solver sees an equivalent residual of 51×25 entries
instead of n×25 (`_compress`: a thin QR of the n×51 data matrix ``(τ̂, 1, θ)``). It has the same
loss, ``JᵀJ`` and ``Jᵀr`` at every parameter value, so Levenberg–Marquardt takes the same steps
to rounding; the known-input solve's JVP also uses the rank-1 structure of K and W in H
(`_natural_solve`). The reported loss, residual RMS and report are those of the data's own
residuals (the report's Jacobian is the compressed one: same ``JᵀJ``).

Limits are not modelled in the fit: drop (mask out) postures that touch a joint limit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from jaxhand.dynamics import Dynamics, coupling_pairs
from jaxhand.equilibrium import complete_posture, natural_posture, spd_solve
from jaxhand.skeleton import DOF_NAMES, N_DOF

# --------------------------------------------------------------------------------------------
# Data


class PostureData(eqx.Module):
    """Observed postures for `fit_dynamics`.

    Either postures under known direct inputs (`tau_hat`), or postures in which some angles
    were driven to known values (`known_mask`, `known_values`) and the others observed, or
    both at once. Leading axes before ``n`` (for `fit_dynamics_batch`: one per subject) are
    allowed; all arrays share them.

    **Fields:**

    - `tau_hat`: (..., n, 25) direct inputs [N·m], or None (zero inputs; then `known_mask`
      is needed).
    - `theta`: (..., n, 25) observed angles [rad]; entries not observed may be NaN (they are
      replaced by 0 and never used).
    - `observed_mask`: (..., n, 25) bool, True where `theta` was observed. Default:
      ``isfinite(theta)``.
    - `known_mask`: optional (..., n, 25) bool, True where the angle was driven (known, held
      exactly by `complete_posture`); these entries are not residuals.
    - `known_values`: (..., n, 25) the driven angles [rad] (with `known_mask`).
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

        observed_mask = jnp.isfinite(theta) if observed_mask is None else same("observed_mask", observed_mask, True)
        if (known_mask is None) != (known_values is None):
            raise ValueError("PostureData: known_mask and known_values must be given together")
        if tau_hat is None and known_mask is None:
            raise ValueError("PostureData: needs tau_hat (known inputs) or known_mask/known_values (driven angles)")
        if tau_hat is not None:
            tau_hat = same("tau_hat", tau_hat, False).astype(theta.dtype)
        if known_mask is not None:
            known_mask = same("known_mask", known_mask, True)
            known_values = same("known_values", known_values, False).astype(theta.dtype)
            known_values = jnp.where(known_mask, known_values, 0.0)
            observed_mask = observed_mask & ~known_mask
        self.tau_hat = tau_hat
        self.theta = jnp.where(observed_mask, theta, 0.0)
        self.observed_mask = observed_mask
        self.known_mask = known_mask
        self.known_values = known_values

    @property
    def n_postures(self) -> int:
        return int(self.theta.shape[-2])


# --------------------------------------------------------------------------------------------
# The posture model with a cheap forward-mode derivative


def _natural_parts(k, w, a, c, tau, q):
    h = jnp.diag(k) + a.T @ (w[:, None] * a)
    h_inv = spd_solve(h, jnp.eye(k.shape[0], dtype=h.dtype))
    theta = (tau + q[:, None] * (a.T @ (w * c))[None, :]) @ h_inv  # h_inv is symmetric
    return h_inv, theta


@jax.custom_jvp
def _natural_solve(k, w, a, c, tau, q):
    """Rows ``H⁻¹(τ̂_n + q_n AᵀWc)`` (n, 25): postures for q = 1, with a cheap derivative.

    K and W enter H through rank-1 pieces, so ``∂θ_n/∂K_i = −θ_{n,i} H⁻¹[:, i]`` and
    ``∂θ_n/∂W_k = (q_n c_k − a_k·θ_n) H⁻¹a_k``: both Jacobian blocks are formed from the primal
    alone, and each tangent costs one (n·25)×(25+m) matrix-vector product. Tangents of A, c,
    τ̂ and q use the generic ``H⁻¹(db − dH θ)``.
    """
    return _natural_parts(k, w, a, c, tau, q)[1]


def _is_zero(t):
    return type(t) is jax.custom_derivatives.SymbolicZero


def _natural_solve_jvp(primals, tangents):
    k, w, a, c, tau, q = primals
    dk, dw, da, dc, dtau, dq = tangents
    h_inv, theta = _natural_parts(k, w, a, c, tau, q)
    out = jnp.zeros_like(theta)
    if not _is_zero(dk):
        jk = -h_inv[None, :, :] * theta[:, None, :]  # (n, 25 out, 25 in)
        out = out + jnp.einsum("nji,i->nj", jk, dk)
    if not _is_zero(dw):
        resid = q[:, None] * c[None, :] - theta @ a.T  # (n, m): q_n c_k − a_k·θ_n
        jw = (h_inv @ a.T)[None, :, :] * resid[:, None, :]  # (n, 25, m)
        out = out + jnp.einsum("njk,k->nj", jw, dw)
    if not (_is_zero(da) and _is_zero(dc) and _is_zero(dtau) and _is_zero(dq)):
        da = jnp.zeros_like(a) if _is_zero(da) else da
        dc = jnp.zeros_like(c) if _is_zero(dc) else dc
        dtau = jnp.zeros_like(tau) if _is_zero(dtau) else dtau
        dq = jnp.zeros_like(q) if _is_zero(dq) else dq
        # db − dH θ for dH = dAᵀWA + AᵀW dA, db = dτ̂ + q (dAᵀWc + AᵀW dc) + dq AᵀWc
        wa = w[:, None] * a
        dbias = (w * c) @ da + (w * dc) @ a
        rhs = dtau + q[:, None] * dbias[None, :] + dq[:, None] * (a.T @ (w * c))[None, :]
        rhs = rhs - theta @ (da.T @ wa + wa.T @ da)
        out = out + rhs @ h_inv
    return theta, out


_natural_solve.defjvp(_natural_solve_jvp, symbolic_zeros=True)


def _posture_model(dyn: Dynamics, data: PostureData) -> Float[Array, "n 25"]:
    """The postures the model predicts for `data` (one subject): eq. (7) or its completion."""
    h = dyn.hessian()
    n = data.theta.shape[0]
    tau = jnp.zeros((n, N_DOF), h.dtype) if data.tau_hat is None else data.tau_hat
    if data.known_mask is None:
        return _natural_solve(dyn.stiffness, dyn.gains, dyn.coupling, dyn.offset, tau, jnp.ones(n, h.dtype))
    return complete_posture(dyn, data.known_mask, data.known_values, data.tau_hat)


def _posture_model_core(dyn: Dynamics, data: PostureData) -> Float[Array, "n 25"]:
    if data.known_mask is None:
        return natural_posture(dyn, data.tau_hat)
    return complete_posture(dyn, data.known_mask, data.known_values, data.tau_hat)


def predict_postures(dyn: Dynamics, data: PostureData) -> Float[Array, "n 25"]:
    """The model's postures for the inputs / driven angles of `data` (one subject) [rad]."""
    return _posture_model(dyn, data)


def posture_residuals(dyn: Dynamics, data: PostureData) -> Float[Array, "n 25"]:
    """``θ_model − θ_observed`` [rad] where observed (and not driven), 0 elsewhere (one subject).

    Differentiable in every leaf of `dyn` (float64 finite-difference tested)."""
    return jnp.where(data.observed_mask, _posture_model(dyn, data) - data.theta, 0.0)


def fitting_loss(dyn: Dynamics, data: PostureData) -> Float[Array, ""]:
    """``½ Σ residual²`` [rad²]: the objective of `fit_dynamics` (scipy's "cost")."""
    r = posture_residuals(dyn, data)
    return 0.5 * jnp.sum(r**2)


# --------------------------------------------------------------------------------------------
# Parametrisation


@dataclass(frozen=True)
class _Layout:
    """Static map between the free parameter vector y and a `Dynamics`."""

    m: int
    pair_a: tuple[int, ...]
    pair_b: tuple[int, ...]
    fit_coupling: bool
    fit_offset: bool
    gauge: str  # "none" | "geometric_mean" | a DOF name
    names: tuple[str, ...]  # physical parameter names, for the report

    @property
    def components(self) -> tuple[tuple[int, ...], ...]:
        """DOF sets joined by couplings (connected components of the pair graph)."""
        parent = list(range(N_DOF))

        def root(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for a, b in zip(self.pair_a, self.pair_b):
            parent[root(a)] = root(b)
        groups: dict[int, list[int]] = {}
        for i in range(N_DOF):
            groups.setdefault(root(i), []).append(i)
        return tuple(tuple(g) for g in sorted(groups.values()))

    @property
    def held(self) -> tuple[tuple[int, tuple[int, ...]], ...]:
        """(held DOF, its component) per gauge constraint. In each component one DOF's
        log K is ``Σ_component log K0 − Σ_others``: the component's geometric mean is held
        (or, with a DOF-name gauge, that DOF's own K in its component)."""
        if self.gauge == "none":
            return ()
        named = None if self.gauge == "geometric_mean" else DOF_NAMES.index(self.gauge)
        out = []
        for comp in self.components:
            out.append((named if named in comp else comp[0], comp))
        return tuple(out)

    @property
    def k_free(self) -> tuple[int, ...]:
        held = {h for h, _ in self.held}
        return tuple(i for i in range(N_DOF) if i not in held)

    @property
    def n_params(self) -> int:
        return len(self.k_free) + self.m * (1 + int(self.fit_coupling) + int(self.fit_offset))

    def k_map(self, dtype) -> Float[Array, "25 p_k"]:
        """d log K / d y_K (a constant matrix)."""
        free = self.k_free
        col = {i: j for j, i in enumerate(free)}
        g = np.zeros((N_DOF, len(free)))
        g[list(free), np.arange(len(free))] = 1.0
        named = None if self.gauge in ("none", "geometric_mean") else DOF_NAMES.index(self.gauge)
        for h, comp in self.held:
            if h != named:  # geometric mean held: the held DOF compensates the others
                for i in comp:
                    if i != h:
                        g[h, col[i]] = -1.0
        return jnp.asarray(g, dtype)

    def k_fixed(self, template: Dynamics) -> Float[Array, "25"]:
        """The constant part of log K: the held sums (or the held DOF's own log K)."""
        log_k0 = jnp.log(template.stiffness)
        out = jnp.zeros(N_DOF, log_k0.dtype)
        named = None if self.gauge in ("none", "geometric_mean") else DOF_NAMES.index(self.gauge)
        for h, comp in self.held:
            value = log_k0[h] if h == named else jnp.sum(log_k0[jnp.asarray(comp)])
            out = out.at[h].set(value)
        return out

    def pack(self, dyn: Dynamics) -> Float[Array, " p"]:
        log_k = jnp.log(dyn.stiffness)
        parts = [log_k[jnp.asarray(self.k_free)], jnp.log(dyn.gains * self._row_norm2(dyn))]
        if self.fit_coupling:
            parts.append(self._phi(dyn))
        if self.fit_offset:
            parts.append(dyn.offset / jnp.sqrt(self._row_norm2(dyn)))
        return jnp.concatenate(parts)

    def _row_norm2(self, dyn):
        if not self.fit_coupling:
            return jnp.ones_like(dyn.gains)
        return jnp.sum(dyn.coupling**2, axis=1)

    def _phi(self, dyn):
        r = jnp.arange(self.m)
        return jnp.arctan2(-dyn.coupling[r, jnp.asarray(self.pair_a)], dyn.coupling[r, jnp.asarray(self.pair_b)])

    def unpack(self, y: Float[Array, " p"], template: Dynamics) -> Dynamics:
        """The `Dynamics` at y; `template` supplies what is not fitted (and the gauge)."""
        nk, m = len(self.k_free), self.m
        log_k = self.k_map(y.dtype) @ y[:nk] + self.k_fixed(template).astype(y.dtype)
        i = nk
        gains = jnp.exp(y[i : i + m])
        i += m
        coupling, offset = template.coupling, template.offset
        if self.fit_coupling:
            phi = y[i : i + m]
            i += m
            r = jnp.arange(m)
            coupling = (
                jnp.zeros((m, N_DOF), y.dtype)
                .at[r, jnp.asarray(self.pair_a)]
                .set(-jnp.sin(phi))
                .at[r, jnp.asarray(self.pair_b)]
                .set(jnp.cos(phi))
            )
            if not self.fit_offset:
                offset = offset / jnp.sqrt(self._row_norm2(template))
        if self.fit_offset:
            offset = y[i : i + m]
        return Dynamics(jnp.exp(log_k), coupling, gains, offset, pair_names=template.pair_names, rest=template.rest)

    def physical_map(self, y: Float[Array, " p"]) -> Float[Array, "q p"]:
        """d(log K, log W, slope, c) / dy: to express the covariance in physical parameters."""
        nk, m = len(self.k_free), self.m
        blocks = [jnp.concatenate([self.k_map(y.dtype), jnp.zeros((N_DOF, self.n_params - nk), y.dtype)], 1)]
        eye = jnp.eye(self.n_params, dtype=y.dtype)
        blocks.append(eye[nk : nk + m])
        i = nk + m
        if self.fit_coupling:
            phi = y[i : i + m]
            blocks.append(eye[i : i + m] * (1.0 / jnp.cos(phi) ** 2)[:, None])  # d tanφ / dφ
            i += m
        if self.fit_offset:
            blocks.append(eye[i : i + m])
        return jnp.concatenate(blocks, 0)


def _make_layout(initial: Dynamics, fit_coupling: bool, fit_offset: bool, gauge: str) -> _Layout:
    m = initial.n_couplings
    if fit_coupling or fit_offset or initial.pair_names:
        a, b = coupling_pairs(initial)
    else:
        a = b = np.zeros(m, int)
    named = fit_coupling or fit_offset or initial.pair_names
    pairs = [f"{DOF_NAMES[i]}-{DOF_NAMES[j]}" for i, j in zip(a, b)] if named else [str(k) for k in range(m)]
    names = [f"K[{n}]" for n in DOF_NAMES] + [f"W[{p}]" for p in pairs]
    if fit_coupling:
        names += [f"slope[{p}]" for p in pairs]
    if fit_offset:
        names += [f"c[{p}]" for p in pairs]
    return _Layout(m, tuple(int(i) for i in a), tuple(int(j) for j in b), fit_coupling, fit_offset, gauge, tuple(names))


# --------------------------------------------------------------------------------------------
# Results


class Identifiability(eqx.Module):
    """How well each fitted parameter is determined (Gauss–Newton approximation).

    The covariance of the free parameters is ``σ² (JᵀJ)⁻¹`` (J the residual Jacobian at the
    solution, σ the angle noise: `noise_std` if given, else estimated from the residuals),
    mapped to the physical parameters. Where a coupling is strong, K and W share the diagonal
    of ``K + AᵀWA`` and a stiffness alone is poorly determined: its standard error is large and
    it correlates strongly with a gain; both show here.

    **Fields** (q physical parameters, named in `names`):

    - `names`: static, ``"K[I2x]"``, ``"W[I3x-I4x]"``, ``"slope[I3x-I4x]"``, ``"c[...]"``.
    - `std_error`: (q,) standard errors: *relative* for K and W (of their logs), absolute for
      slopes (dimensionless) and offsets c [rad]. Parameters held by the gauge are reported
      relative to the gauge.
    - `std_error_per_noise`: (q,) the same per radian of angle noise (independent of the data's
      noise; useful for noise-free data).
    - `poorly_determined`: (q,) bool, ``std_error > threshold``.
    - `max_correlation`: (q,) largest absolute correlation with another parameter.
    - `correlated_with`: (q,) index (into `names`) of that parameter.
    - `noise_std`: () σ used [rad].
    - `threshold`: () the flagging threshold.
    """

    std_error: Float[Array, " q"]
    std_error_per_noise: Float[Array, " q"]
    poorly_determined: Bool[Array, " q"]
    max_correlation: Float[Array, " q"]
    correlated_with: Int[Array, " q"]
    noise_std: Float[Array, ""]
    threshold: Float[Array, ""]
    names: tuple[str, ...] = eqx.field(static=True)

    def flagged(self) -> list[str]:
        """Names of the poorly determined parameters (one subject)."""
        return [n for n, bad in zip(self.names, np.asarray(self.poorly_determined)) if bad]

    def worst(self, prefix: str = "") -> tuple[str, float]:
        """The parameter (optionally of one kind, e.g. ``"K["``) with the largest standard error."""
        se = np.asarray(self.std_error)
        idx = [i for i, n in enumerate(self.names) if n.startswith(prefix)]
        i = max(idx, key=lambda j: se[j])
        return self.names[i], float(se[i])

    def summary(self) -> str:
        se, corr, partner = (np.asarray(x) for x in (self.std_error, self.max_correlation, self.correlated_with))
        lines = [f"noise σ = {np.rad2deg(float(self.noise_std)):.3g} deg; flagged (std error > {float(self.threshold):g}):"]
        for i in np.flatnonzero(np.asarray(self.poorly_determined)):
            lines.append(f"  {self.names[i]}: std error {se[i]:.3g}, correlation {corr[i]:+.2f} with {self.names[partner[i]]}")
        if len(lines) == 1:
            lines.append("  none")
        return "\n".join(lines)


class FitResult(eqx.Module):
    """The outcome of `fit_dynamics` (leading subject axis from `fit_dynamics_batch`).

    **Fields:**

    - `dynamics`: the fitted `Dynamics`.
    - `loss`: () final ``½ Σ residual²`` [rad²].
    - `n_steps`: () solver steps taken.
    - `residual_rms`: (25,) RMS residual per DOF [rad] (NaN where a DOF has no residuals).
    - `result`: the optimistix `RESULTS` code; `converged`: () bool, result is successful.
    - `report`: the `Identifiability` of each parameter.
    - `n_residuals`: () number of residual entries used (observed and not driven).
    """

    dynamics: Dynamics
    loss: Float[Array, ""]
    n_steps: Int[Array, ""]
    residual_rms: Float[Array, "25"]
    result: optx.RESULTS
    converged: Bool[Array, ""]
    report: Identifiability
    n_residuals: Int[Array, ""]

    def worst_dof(self, truth: Dynamics, what: Literal["stiffness", "gains"] = "stiffness") -> tuple[str, float]:
        """Against a known truth (synthetic data): the parameter with the largest relative error."""
        fit, ref = np.asarray(getattr(self.dynamics, what)), np.asarray(getattr(truth, what))
        err = np.abs(fit / ref - 1.0)
        i = int(np.argmax(err))
        names = DOF_NAMES if what == "stiffness" else [f"{a}-{b}" for a, b in self.dynamics.pair_names] or [str(k) for k in range(len(err))]
        return names[i], float(err[i])


# --------------------------------------------------------------------------------------------
# The solve


_SOLVER_SCALE = float(np.rad2deg(1.0))


def _residual_fn(layout: _Layout, implementation: str, scale: float = 1.0):
    model = _posture_model if implementation == "fast" else _posture_model_core

    def fn(y, args):
        template, data = args
        dyn = layout.unpack(y, template)
        r = jnp.where(data.observed_mask, model(dyn, data) - data.theta, 0.0).reshape(-1)
        return r if scale == 1.0 else scale * r

    return fn


def _compress(data: PostureData):
    """An equivalent, smaller residual for fully observed postures under known inputs.

    The residuals are ``r_n = L d_n`` with ``L = [H⁻¹, H⁻¹AᵀWc, −I]`` (25×51), linear in each
    posture's data row ``d_n = (τ̂_n, 1, θ_n)``. With ``D = QR`` (thin QR of the n×51 data
    matrix), ``Σ_n |r_n|² = ‖R Lᵀ‖²_F`` for every parameter value, so the 51×25 residuals
    ``L R_j`` have the same loss, the same ``JᵀJ`` and the same ``Jᵀr`` as the n×25 ones, and
    Gauss–Newton / Levenberg–Marquardt take the same steps (to rounding) at ~n/51 of the cost.
    Returns the rows' (inputs, bias weight, observed angles).
    """
    n = data.theta.shape[0]
    d = jnp.concatenate([data.tau_hat, jnp.ones((n, 1), data.theta.dtype), data.theta], axis=1)
    r = jnp.linalg.qr(d, mode="r")
    return r[:, :N_DOF], r[:, N_DOF], r[:, N_DOF + 1 :]


def _compressed_residual_fn(layout: _Layout, scale: float = 1.0):
    def fn(y, args):
        template, (tau, q, theta) = args
        dyn = layout.unpack(y, template)
        r = (_natural_solve(dyn.stiffness, dyn.gains, dyn.coupling, dyn.offset, tau, q) - theta).reshape(-1)
        return r if scale == 1.0 else scale * r

    return fn


def _can_compress(data: PostureData, implementation: str) -> bool:
    """Concrete data only (outside jit): fully observed, known inputs, nothing driven, n > 51."""
    return (
        implementation == "fast"
        and data.known_mask is None
        and data.tau_hat is not None
        and data.theta.shape[-2] > 2 * N_DOF + 1
        and bool(np.all(np.asarray(data.observed_mask)))
    )


def _report(layout: _Layout, y, template, data, compressed=None) -> Identifiability:
    if compressed is None:
        fn, args = _residual_fn(layout, "fast"), (template, data)
    else:
        fn, args = _compressed_residual_fn(layout), (template, compressed)
    r = fn(y, args)
    jac = jax.jacfwd(fn)(y, args)
    n_used = jnp.sum(data.observed_mask)
    dof = jnp.maximum(n_used - layout.n_params, 1)
    sigma = jnp.sqrt(jnp.sum(r**2) / dof)
    jtj = jac.T @ jac
    evals, evecs = jnp.linalg.eigh(jtj)
    floor = jnp.maximum(evals[-1], jnp.finfo(y.dtype).tiny) * 1e-13
    inv = (evecs / jnp.maximum(evals, floor)) @ evecs.T
    pm = layout.physical_map(y)
    cov = pm @ inv @ pm.T
    se_unit = jnp.sqrt(jnp.maximum(jnp.diag(cov), 0.0))
    corr = cov / (se_unit[:, None] * se_unit[None, :])
    corr = jnp.where(jnp.eye(len(se_unit), dtype=bool) | ~jnp.isfinite(corr), 0.0, jnp.abs(corr))
    se = sigma * se_unit
    return Identifiability(
        std_error=se,
        std_error_per_noise=se_unit,
        poorly_determined=jnp.zeros(se.shape, bool),  # set by _finish_report
        max_correlation=jnp.max(corr, axis=1),
        correlated_with=jnp.argmax(corr, axis=1),
        noise_std=sigma,
        threshold=jnp.zeros((), y.dtype),
        names=layout.names,
    )


def _finish_report(result: FitResult, noise_std, threshold) -> FitResult:
    """Apply a given noise level and the flagging threshold (outside jit: no recompilation)."""
    rep = result.report
    sigma = rep.noise_std if noise_std is None else jnp.full_like(rep.noise_std, noise_std)
    se = sigma[..., None] * rep.std_error_per_noise
    thr = jnp.full_like(rep.noise_std, threshold)
    rep = eqx.tree_at(lambda r: (r.std_error, r.noise_std, r.threshold, r.poorly_determined), rep, (se, sigma, thr, se > thr[..., None]))
    return eqx.tree_at(lambda r: r.report, result, rep)


def _fit_one(y0, template, data, *, layout, solver, max_steps, throw, options, implementation, compress=False):
    fn = _residual_fn(layout, implementation)
    # The solver sees the residuals in degrees: Levenberg-Marquardt's initial damping (λ = 1)
    # is then small against JᵀJ and the first steps are nearly Gauss-Newton steps.
    if compress:
        compressed = _compress(data)
        scaled, solver_args = _compressed_residual_fn(layout, _SOLVER_SCALE), (template, compressed)
    else:
        compressed = None
        scaled, solver_args = _residual_fn(layout, implementation, _SOLVER_SCALE), (template, data)
    sol = optx.least_squares(scaled, solver, y0, args=solver_args, options=options, max_steps=max_steps, throw=throw)
    y = sol.value
    dyn = layout.unpack(y, template)
    r = fn(y, (template, data)).reshape(data.theta.shape)
    count = jnp.sum(data.observed_mask, axis=0)
    rms = jnp.where(count > 0, jnp.sqrt(jnp.sum(r**2, axis=0) / jnp.maximum(count, 1)), jnp.nan)
    report = _report(layout, y, template, data, compressed)
    return FitResult(
        dynamics=dyn,
        loss=0.5 * jnp.sum(r**2),
        n_steps=sol.stats["num_steps"],
        residual_rms=rms,
        result=sol.result,
        converged=sol.result == optx.RESULTS.successful,
        report=report,
        n_residuals=jnp.sum(data.observed_mask),
    )


def _print_progress(**kwargs) -> None:
    """Compact per-step progress for the default solver (step, loss, step size; not y)."""
    pieces = [(name, value) for key, (name, value) in kwargs.items() if not key.startswith("y")]
    if pieces:
        jax.debug.print(", ".join(f"{name}: {{}}" for name, _ in pieces), *(v for _, v in pieces))


def _default_solver(rtol, atol, progress):
    return optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()), verbose=_print_progress if progress else False
    )


def _check_initial(initial: Dynamics, batched: bool) -> None:
    if not isinstance(initial, Dynamics):
        raise ValueError(f"initial: expected a jaxhand Dynamics, got {type(initial).__name__}")
    k, w = np.asarray(initial.stiffness), np.asarray(initial.gains)
    if not np.all(np.isfinite(k)) or np.any(k <= 0):
        bad = sorted({DOF_NAMES[i] for i in np.flatnonzero(np.any(~(k.reshape(-1, N_DOF) > 0), axis=0))})
        raise ValueError(f"initial.stiffness must be positive and finite (log parametrisation); not at {bad}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError("initial.gains must be positive and finite to be fitted (log parametrisation)")
    if not np.all(np.isfinite(np.asarray(initial.coupling))) or not np.all(np.isfinite(np.asarray(initial.offset))):
        raise ValueError("initial.coupling and initial.offset must be finite")


def _resolve_gauge(gauge: str, data: PostureData) -> str:
    if gauge == "auto":
        has_input = data.tau_hat is not None and bool(np.any(np.asarray(data.tau_hat) != 0))
        return "none" if has_input else "geometric_mean"
    if gauge in ("none", "geometric_mean") or gauge in DOF_NAMES:
        return gauge
    raise ValueError(f"gauge: expected 'auto', 'none', 'geometric_mean' or a DOF name, got {gauge!r}")


def _prepare(initial, data, batched, solver, rtol, atol, progress, fit_coupling, fit_offset, gauge, options, implementation):
    _check_initial(initial, batched)
    if not isinstance(data, PostureData):
        raise ValueError(f"data: expected a PostureData, got {type(data).__name__}")
    want = 3 if batched else 2
    if data.theta.ndim != want:
        raise ValueError(f"data.theta: expected {want} axes ({'subjects, ' if batched else ''}n, 25), got shape {data.theta.shape}")
    if not bool(np.any(np.asarray(data.observed_mask))):
        raise ValueError("data: no observed angles (all missing or driven)")
    if implementation not in ("fast", "core"):
        raise ValueError(f"implementation: expected 'fast' or 'core', got {implementation!r}")
    gauge = _resolve_gauge(gauge, data)
    layout = _make_layout(initial, fit_coupling, fit_offset, gauge)
    if solver is None:
        solver = _default_solver(rtol, atol, progress)
    elif not isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        raise ValueError(f"solver: expected an optimistix least-squares solver, got {type(solver).__name__}")
    options = {} if options is None else dict(options)
    return layout, solver, options


@eqx.filter_jit
def _fit_jit(y0, template, data, static):
    return _fit_one(y0, template, data, **static.kwargs)


@eqx.filter_jit
def _fit_packed_jit(template, data, static, noise_std, threshold):
    # fit_dynamics' path: packing and the report's noise/threshold inside the one compiled call
    # (they are arrays here, so new values do not recompile; eager ops cost ~ms per call).
    y0 = static.kwargs["layout"].pack(template)
    return _finish_report(_fit_one(y0, template, data, **static.kwargs), noise_std, threshold)


class _Static(eqx.Module):
    """Hashable bundle of the static settings (one compilation per distinct bundle)."""

    kwargs: dict = eqx.field(static=True)


def _static(layout, solver, max_steps, throw, options, implementation, compress=False):
    return _Static(
        kwargs=_HashableDict(
            compress=compress,
            layout=layout,
            solver=solver,
            max_steps=max_steps,
            throw=throw,
            options=_HashableDict(options),
            implementation=implementation,
        )
    )


class _HashableDict(dict):
    def __hash__(self):
        return hash(tuple(sorted((k, _hashable(v)) for k, v in self.items())))


def _hashable(v):
    try:
        hash(v)
        return v
    except TypeError:
        return repr(v)


def fit_dynamics(
    initial: Dynamics,
    data: PostureData,
    *,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    fit_coupling: bool = False,
    fit_offset: bool = False,
    gauge: str = "auto",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    throw: bool = False,
    progress: bool = False,
    options: dict[str, Any] | None = None,
    implementation: Literal["fast", "core"] = "fast",
    noise_std: float | None = None,
    threshold: float = 0.1,
    hand=None,
    silhouette_options: dict[str, Any] | None = None,
) -> FitResult:
    """Fit K and W (and optionally A and c) of one hand to observed postures.

    Observed silhouettes work too: pass a `jaxhand.fitting.SilhouetteMotions` as `data` together with
    the `hand` whose surface is rendered; the call is then
    `jaxhand.fitting.fit_dynamics_silhouettes(initial, hand, data, solver=..., max_steps=...,
    throw=..., **silhouette_options)` (which K and W to fit, image size, sigma: see there)
    and returns its `SilhouetteDynamicsFit`.

    **Arguments:**

    - `initial`: the starting `Dynamics` (stiffness and gains > 0; each row of A must couple a
      pair of DOF when `fit_coupling`/`fit_offset`). What is not fitted is held at its value.
    - `data`: a `PostureData` with (n, 25) arrays.
    - `solver`: any optimistix least-squares solver; default
      ``LevenbergMarquardt(rtol, atol, linear_solver=lineax.Normal(lineax.Cholesky()))``.
    - `fit_coupling`: also fit each coupling line's direction (rows of A stay unit normals).
    - `fit_offset`: also fit c (the lines' intercepts).
    - `gauge`: ``"auto"``, ``"none"``, ``"geometric_mean"`` or a DOF name (module docstring).
    - `max_steps`, `rtol`, `atol`: solver limits and tolerances (`rtol`/`atol` for the default
      solver only; optimistix applies them to the parameters (log K, log W, φ, c) and to the
      loss, which the solver sees with the residuals in degrees).
    - `throw`: raise if the solver fails (else the failure is in `FitResult.result`).
    - `progress`: print the solver's progress (the default solver's ``verbose``) and a summary.
    - `options`: passed to `optimistix.least_squares`, e.g. ``{"jac": "bwd"}``.
    - `implementation`: ``"fast"`` (custom-JVP posture solve) or ``"core"`` (differentiate
      through `natural_posture` / `complete_posture`).
    - `noise_std`: angle noise [rad] for the identifiability report (default: estimated).
    - `threshold`: standard error above which the report flags a parameter.

    **Returns:** a `FitResult`.

    Raises `ValueError` for a non-positive or non-finite initial stiffness or gain, data of the
    wrong shape, no observed angles, or an unknown option.
    """
    from .silhouette_dynamics import SilhouetteMotions, fit_dynamics_silhouettes

    if isinstance(data, SilhouetteMotions):
        if hand is None:
            raise ValueError("hand: fitting to silhouettes (SilhouetteMotions data) needs the Hand whose surface is rendered")
        return fit_dynamics_silhouettes(initial, hand, data, solver=solver, max_steps=max_steps, throw=throw, **(silhouette_options or {}))
    layout, solver, options = _prepare(initial, data, False, solver, rtol, atol, progress, fit_coupling, fit_offset, gauge, options, implementation)
    template = initial
    static = _static(layout, solver, max_steps, throw, options, implementation, _can_compress(data, implementation))
    dtype = np.result_type(np.asarray(initial.stiffness).dtype, np.float32)
    noise = None if noise_std is None else np.asarray(noise_std, dtype)
    out = _fit_packed_jit(template, data, static, noise, np.asarray(threshold, dtype))
    if progress:
        print(
            f"fit_dynamics: {int(out.n_steps)} steps, loss {float(out.loss):.6g} rad², "
            f"RMS {np.rad2deg(math.sqrt(2 * float(out.loss) / max(int(out.n_residuals), 1))):.4g} deg, "
            f"converged {bool(out.converged)}\n{out.report.summary()}"
        )
    return out


def _stack(items, name):
    if isinstance(items, (list, tuple)):
        if not items:
            raise ValueError(f"{name}: expected at least one subject")
        return jax.tree.map(lambda *xs: jnp.stack(xs), *items)
    return items


def fit_dynamics_batch(
    initials: Dynamics | Sequence[Dynamics],
    datas: PostureData | Sequence[PostureData],
    *,
    shard: bool = True,
    devices: Sequence[jax.Device] | None = None,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    fit_coupling: bool = False,
    fit_offset: bool = False,
    gauge: str = "auto",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    throw: bool = False,
    options: dict[str, Any] | None = None,
    implementation: Literal["fast", "core"] = "fast",
    noise_std: float | None = None,
    threshold: float = 0.1,
) -> FitResult:
    """Fit many subjects at once: `fit_dynamics` vmapped over subjects and sharded over devices.

    The subject axis is split over a 1-D mesh of `devices` (default ``jax.devices()``): the
    inputs are placed with a ``NamedSharding`` on that axis and the jitted, vmapped fit is
    partitioned by XLA, each device solving its own subjects (padded to a multiple of the device
    count by repeating the last subject; the padding is dropped). The solver loop runs until
    every subject has converged; converged subjects are held fixed meanwhile, so each subject's
    result equals its own `fit_dynamics` (to rounding).

    **Arguments:**

    - `initials`: a `Dynamics` whose leaves have a leading subject axis (s, ...), or a list of
      `Dynamics` (stacked; same pairs).
    - `datas`: a `PostureData` with (s, n, 25) arrays, or a list of PostureData of equal n.
    - `shard`: False runs a plain `jax.vmap` on the default device.
    - other arguments as `fit_dynamics` (one gauge for all subjects).

    **Returns:** a `FitResult` whose leaves have a leading subject axis (s, ...).
    """
    initials = _stack(initials, "initials")
    datas = _stack(datas, "datas")
    if not isinstance(initials, Dynamics) or initials.stiffness.ndim != 2:
        raise ValueError("initials: expected a Dynamics with a leading subject axis (stiffness (s, 25)) or a list of Dynamics")
    s = initials.stiffness.shape[0]
    if not isinstance(datas, PostureData) or datas.theta.ndim != 3 or datas.theta.shape[0] != s:
        raise ValueError(f"datas: expected a PostureData with arrays (s={s}, n, 25), got {getattr(getattr(datas, 'theta', None), 'shape', None)}")
    first = jax.tree.map(lambda x: x[0], initials)
    layout, solver, options = _prepare(first, datas, True, solver, rtol, atol, False, fit_coupling, fit_offset, gauge, options, implementation)
    _check_initial(initials, True)
    y0 = jax.vmap(layout.pack)(initials)
    static = _static(layout, solver, max_steps, throw, options, implementation, _can_compress(datas, implementation))
    if not shard:
        return _finish_report(_batch_jit(y0, initials, datas, static), noise_std, threshold)
    devices = list(jax.devices() if devices is None else devices)
    nd = len(devices)
    pad = (-s) % nd
    args = (y0, initials, datas)
    if pad:
        args = jax.tree.map(lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)]), args)
    mesh = jax.sharding.Mesh(np.array(devices), ("subject",))
    out = _sharded_jit(args, static, mesh)
    return _finish_report(jax.tree.map(lambda x: x[:s], out), noise_std, threshold)


@eqx.filter_jit
def _batch_jit(y0, initials, datas, static):
    return jax.vmap(lambda y, t, d: _fit_one(y, t, d, **static.kwargs))(y0, initials, datas)


def _sharded_jit(args, static, mesh):
    # jit of the vmapped fit over inputs sharded on the subject axis: XLA partitions the
    # batch over the mesh (GSPMD). (``jax.shard_map`` would let each device stop on its own,
    # but optimistix 0.1.0's internal zeros are not marked device-varying under shard_map.)
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("subject"))
    args = jax.device_put(args, sharding)
    return _batch_jit(*args, static)
