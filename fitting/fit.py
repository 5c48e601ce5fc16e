"""End-to-end fitting of the hand's springs and couplings (K, W; optionally A, c, θ₀) to postures.

`fit_dynamics` minimises ``½ Σ (θ_model − θ_observed)²`` over the observed, not driven, angles
of a `PostureData` with an optimistix least-squares solver (Levenberg–Marquardt by default,
`jaxhand.fitting.solvers.default_solver`), differentiating through the core's posture solve:
`jaxhand.natural_posture` for known inputs, `jaxhand.complete_posture` for driven angles
(`jaxhand.fitting.posture_data`). The springs' rest posture θ₀ (`Dynamics.rest`) is held at
its value, or fitted with ``fit_rest=True``. What is free and how the scale gauge is held:
`jaxhand.fitting.parametrisation`. What the data determine: `jaxhand.fitting.identifiability`;
a fit whose data cannot determine its parameters is never reported converged.

With known inputs, nothing driven, every angle observed and more than 51 postures, the solver
sees the equivalent compressed residual of `CompressedPostures` (51×25 entries instead of
n×25: the same loss, ``JᵀJ`` and ``Jᵀr``, so the same steps). The reported loss, residual RMS
and noise estimate are those of the data's own residuals. Speed against scipy:
`benchmarks/results/fit.md`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from jaxhand._numbers import is_integer, is_real_number
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.dynamics import Dynamics
from jaxhand.skeleton import DOF_NAMES, N_DOF

from .identifiability import Identifiability, identifiability
from .parametrisation import DynamicsParametrisation, resolve_gauge
from .posture_data import PostureData, can_compress, compress_postures, compressed_residuals, posture_residuals
from .solvers import default_solver

__all__ = ["FitResult", "PostureData", "fit_dynamics", "fit_dynamics_batch"]


class FitResult(eqx.Module):
    """The outcome of `fit_dynamics` (leading subject axis from `fit_dynamics_batch`).

    **Fields:**

    - `dynamics`: the fitted `Dynamics`.
    - `loss`: () final ``½ Σ residual²`` [rad²].
    - `n_steps`: () solver steps taken.
    - `residual_rms`: (25,) RMS residual per DOF [rad] (NaN where a DOF has no residuals).
    - `result`: the optimistix `RESULTS` code of the solver.
    - `converged`: () bool, the solver succeeded **and** the data determine every fitted
      parameter (`identifiable`); `status` says which part failed.
    - `report`: the `Identifiability` of each parameter.
    - `n_residuals`: () number of residual entries used (observed and not driven).
    """

    dynamics: Dynamics
    loss: Float[Array, ""]
    n_steps: Int[Array, ""]
    residual_rms: Float[Array, "25"]
    result: optx.RESULTS
    converged: Array
    report: Identifiability
    n_residuals: Int[Array, ""]

    @property
    def identifiable(self) -> Array:
        """() bool: more residuals than free parameters and a Jacobian of full rank."""
        return self.report.identifiable

    @property
    def status(self) -> str | tuple[str, ...]:
        """``"converged"``, ``"not identifiable"`` (the data cannot determine the parameters,
        whatever the solver did), ``"max steps reached"`` or ``"solver failed"`` (a tuple of
        them for a batch of subjects)."""
        code = np.asarray(self.result._value)
        ok = code == np.asarray(optx.RESULTS.successful._value)
        steps = np.isin(code, [optx.RESULTS.max_steps_reached._value, optx.RESULTS.nonlinear_max_steps_reached._value])
        ident = np.asarray(self.report.identifiable)
        words = np.where(~ident, "not identifiable", np.where(ok, "converged", np.where(steps, "max steps reached", "solver failed")))
        return str(words) if words.ndim == 0 else tuple(str(w) for w in words)

    def worst_dof(self, truth: Dynamics, what: Literal["stiffness", "gains"] = "stiffness") -> tuple[str, float]:
        """Against a known truth (synthetic data): the parameter with the largest relative error."""
        if what not in ("stiffness", "gains"):
            raise ValueError(f"what: expected 'stiffness' or 'gains', got {what!r}")
        if not isinstance(truth, Dynamics):
            raise ValueError(f"truth: expected a jaxhand Dynamics, got {type(truth).__name__}")
        fit, ref = np.asarray(getattr(self.dynamics, what)), np.asarray(getattr(truth, what))
        if fit.shape != ref.shape:  # a raw NumPy broadcasting error, or a silent broadcast, before
            raise ValueError(f"truth.{what}: expected shape {fit.shape} like the fit's (the same couplings), got {ref.shape}")
        err = np.abs(fit / ref - 1.0)
        i = int(np.argmax(err))
        names = DOF_NAMES if what == "stiffness" else [f"{a}-{b}" for a, b in self.dynamics.pair_names] or [str(k) for k in range(len(err))]
        return names[i], float(err[i])


# The solver sees the residuals in degrees: Levenberg-Marquardt's initial damping (λ = 1) is
# then small against JᵀJ and the first steps are nearly Gauss-Newton steps.
_SOLVER_SCALE = float(np.rad2deg(1.0))


class _Settings(eqx.Module):
    """The static settings of one compiled fit (hashable: one compilation per distinct bundle)."""

    parametrisation: DynamicsParametrisation = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    throw: bool = eqx.field(static=True)
    options: tuple = eqx.field(static=True)
    compress: bool = eqx.field(static=True)
    sequential: bool = eqx.field(static=True)
    anchor: float = eqx.field(static=True)


def _residual_vector(y, args):
    """The data's residuals (flat, radians): compressed rows or the data's own."""
    settings, template, rows = args[:3]
    dyn = settings.parametrisation.unpack(y, template)
    if settings.compress:
        return compressed_residuals(dyn, rows).reshape(-1)
    return posture_residuals(dyn, rows, sequential=settings.sequential).reshape(-1)


def _scaled_residuals(y, args):
    """What the solver sees: the data's residuals, then the anchor's ``anchor·(y − y₀)``."""
    r = _SOLVER_SCALE * _residual_vector(y, args)
    settings, y0 = args[0], args[3]
    if settings.anchor:
        r = jnp.concatenate([r, (_SOLVER_SCALE * settings.anchor) * (y - y0)])
    return r


def _fitted(result: FitResult):
    """What is finite in every fit whose checks passed (the report's standard errors may be
    inf: undetermined parameters)."""
    return result.dynamics, result.loss


def _fit_one(y0, template, data, noise_std, threshold, solver, settings: _Settings) -> FitResult:
    param = settings.parametrisation
    rows = compress_postures(data) if settings.compress else data
    args = (settings, template, rows, y0)
    sol = optx.least_squares(
        _scaled_residuals, solver, y0, args=args, options=dict(settings.options), max_steps=settings.max_steps, throw=settings.throw
    )
    y = sol.value
    dyn = param.unpack(y, template)
    r = posture_residuals(dyn, data, sequential=settings.sequential)
    count = jnp.sum(data.observed_mask, axis=0)
    rms = jnp.where(count > 0, jnp.sqrt(jnp.sum(r**2, axis=0) / jnp.maximum(count, 1)), jnp.nan)
    n_res = jnp.sum(data.observed_mask)
    report = identifiability(param, y, jax.jacfwd(_residual_vector)(y, args), r, n_res, noise_std, threshold)
    return FitResult(
        dynamics=dyn,
        loss=0.5 * jnp.sum(r**2),
        n_steps=sol.stats["num_steps"],
        residual_rms=rms,
        result=sol.result,
        converged=(sol.result == optx.RESULTS.successful) & report.identifiable,
        report=report,
        n_residuals=n_res,
    )


@cacheable_jit(finite=_fitted)
def _fit_jit(template, data, noise_std, threshold, solver, settings):
    # packing and the report inside the one compiled call (eager ops cost ~ms per call); the
    # solver is an argument (its arrays traced, the rest static)
    return _fit_one(settings.parametrisation.pack(template), template, data, noise_std, threshold, solver, settings)


@cacheable_jit(finite=_fitted)
def _batch_jit(initials, datas, noise_std, threshold, solver, settings):
    pack = jax.vmap(settings.parametrisation.pack)
    return jax.vmap(lambda y, t, d: _fit_one(y, t, d, noise_std, threshold, solver, settings))(pack(initials), initials, datas)


# ------------------------------------------------------------------------------------------
# Checks


def _check_settings(rtol, atol, max_steps, noise_std, threshold) -> None:
    for name, v in (("rtol", rtol), ("atol", atol)):
        if not is_real_number(v) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    if not is_integer(max_steps) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive integer, got {max_steps!r}")
    if noise_std is not None and (
        not is_real_number(noise_std) or not math.isfinite(noise_std) or noise_std <= 0
    ):
        raise ValueError(f"noise_std: expected a finite angle > 0 [rad] or None (estimate it), got {noise_std!r}")
    if not is_real_number(threshold) or not math.isfinite(threshold) or threshold <= 0:
        raise ValueError(f"threshold: expected a finite number > 0, got {threshold!r}")


def _check_initial(initial: Dynamics) -> None:
    if not isinstance(initial, Dynamics):
        raise ValueError(f"initial: expected a jaxhand Dynamics, got {type(initial).__name__}")
    k, w = np.asarray(initial.stiffness), np.asarray(initial.gains)
    if not np.all(np.isfinite(k)) or np.any(k <= 0):
        bad = sorted({DOF_NAMES[i] for i in np.flatnonzero(np.any(~(k.reshape(-1, N_DOF) > 0), axis=0))})
        raise ValueError(f"initial.stiffness must be positive and finite (log parametrisation); not at {bad}")
    if not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError("initial.gains must be positive and finite to be fitted (log parametrisation)")
    for name in ("coupling", "offset", "rest"):
        if not np.all(np.isfinite(np.asarray(getattr(initial, name)))):
            raise ValueError(f"initial.{name} must be finite")


def _settings(
    initial, data, batched, solver, rtol, atol, progress, fit_coupling, fit_offset, fit_rest, gauge, max_steps, throw, options, noise_std, threshold,
    sequential=False, anchor=None,
):
    _check_settings(rtol, atol, max_steps, noise_std, threshold)
    if anchor is not None and (not is_real_number(anchor) or not math.isfinite(anchor) or anchor < 0):
        raise ValueError(f"anchor: expected a finite weight >= 0 [rad] or None, got {anchor!r}")
    _check_initial(initial)
    if not batched and np.ndim(initial.stiffness) != 1:
        raise ValueError(
            f"initial: expected one hand's Dynamics (stiffness (25,)), got stiffness of shape {np.shape(initial.stiffness)}; "
            "several subjects: fit_dynamics_batch"
        )
    if not isinstance(data, PostureData):
        raise ValueError(
            f"data: expected a PostureData, got {type(data).__name__} (silhouettes: use jaxhand.fitting.fit_dynamics_silhouettes)"
        )
    want = 3 if batched else 2
    if data.theta.ndim != want:
        raise ValueError(f"data.theta: expected {want} axes ({'subjects, ' if batched else ''}n, 25), got shape {data.theta.shape}")
    if not bool(np.any(np.asarray(data.observed_mask))):
        raise ValueError("data: no observed angles (all missing or driven)")
    first = jax.tree.map(lambda x: x[0], initial) if batched else initial
    param = DynamicsParametrisation.create(
        first, fit_coupling=fit_coupling, fit_offset=fit_offset, fit_rest=fit_rest, gauge=resolve_gauge(gauge, data.has_inputs)
    )
    if solver is None:
        solver = default_solver(rtol, atol, verbose=progress)
    elif not isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        raise ValueError(f"solver: expected an optimistix least-squares solver, got {type(solver).__name__}")
    options = () if options is None else tuple(sorted(dict(options).items()))
    settings = _Settings(param, int(max_steps), bool(throw), options, can_compress(data), sequential, float(anchor or 0.0))
    dtype = np.result_type(np.asarray(initial.stiffness).dtype, np.float32)
    noise = None if noise_std is None else np.asarray(noise_std, dtype)
    return settings, solver, noise, np.asarray(threshold, dtype)


# ------------------------------------------------------------------------------------------
# The solve


def fit_dynamics(
    initial: Dynamics,
    data: PostureData,
    *,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    fit_coupling: bool = False,
    fit_offset: bool = False,
    fit_rest: bool = False,
    gauge: str = "auto",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    throw: bool = False,
    progress: bool = False,
    options: dict[str, Any] | None = None,
    noise_std: float | None = None,
    threshold: float = 0.1,
    anchor: float | None = None,
) -> FitResult:
    """Fit K and W (and optionally A, c and θ₀) of one hand to observed postures.

    **Arguments:**

    - `initial`: the starting `Dynamics` (stiffness and gains > 0; each row of A must couple a
      pair of DOF when `fit_coupling`/`fit_offset`). What is not fitted is held at its value,
      the springs' rest posture `initial.rest` included.
    - `data`: a `PostureData` with (n, 25) arrays (silhouettes: `fit_dynamics_silhouettes`).
    - `solver`: any optimistix least-squares solver; default `default_solver(rtol, atol)`.
    - `fit_coupling`: also fit each coupling line's direction (rows of A stay unit normals).
    - `fit_offset`: also fit c (the lines' intercepts).
    - `fit_rest`: also fit θ₀, the springs' rest posture [rad].
    - `gauge`: ``"auto"``, ``"none"``, ``"geometric_mean"`` or a DOF name
      (`jaxhand.fitting.parametrisation`).
    - `max_steps`: positive solver step limit; `rtol`, `atol`: finite tolerances >= 0 of the
      default solver (optimistix applies them to the parameters (log K, log W, φ, c, θ₀) and
      to the loss, which the solver sees with the residuals in degrees).
    - `throw`: raise if the solver fails (else the failure is in `FitResult.result`).
    - `progress`: print the solver's progress (the default solver's ``verbose``) and a summary.
    - `options`: passed to `optimistix.least_squares`, e.g. ``{"jac": "bwd"}``.
    - `noise_std`: angle noise > 0 [rad] for the identifiability report (default: estimated).
    - `threshold`: standard error (> 0) above which the report flags a parameter.
    - `anchor`: None, or a weight >= 0 [rad] of a weak pull of the fitted parameters (y: log K,
      log W, ..., as `parametrisation` packs them) toward their initial values: residuals
      ``anchor·(y − y₀)`` beside the angles'. Along what the data do not see, the solver
      otherwise wanders as far as the tiniest misfit pushes it (a coupling matrix rounded to
      float32 sent a fit off by a factor of e^10 there), and the report is read at that
      point; a small anchor (1e-3: a parameter off by a factor e weighs as an angle off by
      0.06 deg) holds those at their start and moves the others by well under 1%. The report
      and `FitResult.loss` are the data's alone.

    **Returns:** a `FitResult`; ``converged`` is False (``status == "not identifiable"``) when
    the data cannot determine the fitted parameters.

    Raises `ValueError` for a non-positive or non-finite initial stiffness or gain, data of the
    wrong shape or type, no observed angles, or an invalid option.
    """
    settings, solver, noise, thr = _settings(
        initial, data, False, solver, rtol, atol, progress, fit_coupling, fit_offset, fit_rest, gauge, max_steps, throw, options, noise_std,
        threshold, anchor=anchor,
    )
    out = _fit_jit(initial, data, noise, thr, solver, settings)
    if progress:
        print(
            f"fit_dynamics: {int(out.n_steps)} steps, loss {float(out.loss):.6g} rad², "
            f"RMS {np.rad2deg(math.sqrt(2 * float(out.loss) / max(int(out.n_residuals), 1))):.4g} deg, "
            f"status: {out.status}\n{out.report.summary()}"
        )
    return out


def _stack(items, name):
    if isinstance(items, (list, tuple)):
        if not items:
            raise ValueError(f"{name}: expected at least one subject")
        # named here: NumPy's and JAX's own errors ('all input arrays must have the same shape',
        # 'pytree structure error') say neither which argument nor which subject
        leaves0, tree0 = jax.tree.flatten(items[0])
        for k, item in enumerate(items[1:], 1):
            leaves, tree = jax.tree.flatten(item)
            if tree != tree0:
                raise ValueError(
                    f"{name}[{k}]: expected the structure of {name}[0] ({type(items[0]).__name__} with the same coupling pairs "
                    f"and the same optional fields given), got a different {type(item).__name__}"
                )
            for a, b in zip(leaves0, leaves):
                if np.shape(a) != np.shape(b):
                    raise ValueError(
                        f"{name}[{k}]: expected arrays of shape {np.shape(a)} like {name}[0] (every subject the same size), got {np.shape(b)}"
                    )
        return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *items)  # on the host: no compile per shape
    return items


def fit_dynamics_batch(
    initials: Dynamics | Sequence[Dynamics],
    datas: PostureData | Sequence[PostureData],
    *,
    shard: bool = True,
    devices: Sequence[jax.Device] | None = None,  # pyright: ignore[reportInvalidTypeForm]  (jax.Device is a class, re-exported by assignment)
    solver: optx.AbstractLeastSquaresSolver | None = None,
    fit_coupling: bool = False,
    fit_offset: bool = False,
    fit_rest: bool = False,
    gauge: str = "auto",
    max_steps: int = 256,
    rtol: float = 1e-10,
    atol: float = 1e-10,
    throw: bool = False,
    options: dict[str, Any] | None = None,
    noise_std: float | None = None,
    threshold: float = 0.1,
    anchor: float | None = None,
) -> FitResult:
    """Fit many subjects at once: `fit_dynamics` vmapped over subjects, sharded over devices.

    With ``shard=True`` and more than one device, the subjects are fitted in rounds of one
    subject per device of a 1-D mesh of `devices` (default ``jax.devices()``): each round is one
    compiled call whose subject axis is sharded over the mesh, so any number of subjects runs
    with one compilation (the last round is padded by repeating the last subject; the padding
    is dropped). Within a round the solver loop runs until every subject has converged;
    converged subjects are held fixed meanwhile, so each subject's result equals its own
    `fit_dynamics` (to rounding).

    (Why rounds: jaxlib 0.10's CPU LAPACK kernels split a batch of factorisations over the
    host's intra-op thread pool and block until it is done; several virtual CPU devices each
    blocking a pool thread inside the solver loop left none to do the work, and the fit hung.
    One subject per device, and on CPU driven postures completed one at a time, keeps every
    factorisation unbatched.)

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
    devices = list(jax.devices() if devices is None else devices)
    nd = len(devices)
    sharded = shard and nd > 1
    settings, solver, noise, thr = _settings(
        initials, datas, True, solver, rtol, atol, False, fit_coupling, fit_offset, fit_rest, gauge, max_steps, throw, options, noise_std, threshold,
        sequential=sharded and devices[0].platform == "cpu", anchor=anchor,
    )
    if not sharded:
        return _batch_jit(initials, datas, noise, thr, solver, settings)
    rounds = -(-s // nd)
    pad = rounds * nd - s
    # padding, slicing and gathering on the host: eager device ops would each compile
    args = jax.tree.map(lambda x: np.concatenate([np.asarray(x), np.repeat(np.asarray(x)[-1:], pad, axis=0)]), (initials, datas))
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("subject",)), jax.sharding.PartitionSpec("subject"))
    outs = []
    for r in range(rounds):
        part_initials, part_datas = jax.device_put(jax.tree.map(lambda x: x[r * nd : (r + 1) * nd], args), sharding)
        outs.append(_batch_jit(part_initials, part_datas, noise, thr, solver, settings))
    return jax.tree.map(lambda *xs: jnp.asarray(np.concatenate([np.asarray(x) for x in xs])[:s]), *outs)
