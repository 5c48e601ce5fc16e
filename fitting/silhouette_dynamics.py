"""Springs and couplings (K, W) from multi-view silhouettes of driven motions.

The silhouette counterpart of `jaxhand.fitting.fit_dynamics` (which fits observed joint angles): each
recorded posture is either the natural posture under known direct inputs τ̂
(`natural_posture`) or the completion of known driven angles (`complete_posture`, with optional
inputs); its surface is rendered with `jaxhand.soft_silhouette` in every calibrated view and
compared with the target masks. The free parameters are ``log K`` on a chosen subset of DOF and
``log W`` on a chosen subset of couplings, everything else held at `initial` (a silhouette sees
the visible flexion of a finger, not every spring: fit a small identifiable subset, e.g. the
springs of the DOF the motions drive and the DIP–PIP gain; with driven angles and no inputs
only ratios are identifiable and the held parameters fix the scale). Limits are not modelled
(as in `fit_dynamics`): record motions inside the joint ranges.

Residuals are those of `fit_pose`'s silhouette term, with soft targets calibrated at the
current parameters (`rounds` solves, re-calibrated before each) (see `jaxhand.fitting.silhouette_targets.calibrated_targets`); the solve is optimistix
Levenberg–Marquardt with forward-mode Jacobians (the posture solves are Cholesky
factorisations, not ``lineax.linear_solve``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from jaxhand._numbers import is_integer, is_real_number
from jaxhand.camera import Camera, stack_views
from jaxhand.dynamics import Dynamics
from jaxhand.equilibrium import complete_posture, natural_posture
from jaxhand.hand import Hand
from jaxhand.silhouette import soft_silhouette
from jaxhand.skeleton import DOF_NAMES, N_DOF

from .identifiability import Identifiability, identifiability
from .observations import checked_masks, real_floats
from .pose_stages import IOU_THRESHOLD
from .silhouette_targets import REFERENCE_SIZE, calibrated_targets, pool_masks, silhouette_iou

__all__ = ["SilhouetteMotions", "SilhouetteDynamicsFit", "fit_dynamics_silhouettes", "motion_postures"]


class SilhouetteMotions(eqx.Module):
    """Silhouettes of n recorded postures of driven motions, seen by C calibrated views.

    **Fields:**

    - `masks`: (n, C, H, W) target masks (bool or float in [0, 1]).
    - `cameras`: a Camera batched over the C views (H x W images).
    - `tau_hat`: (n, 25) known direct inputs [N·m], or None (zero).
    - `known_mask`, `known_values`: optional (n, 25) driven angles (held exactly) [rad].
    - `root`: optional (4, 4) known world transform of the hand.
    """

    masks: Float[Array, "n C H W"]
    cameras: Camera
    tau_hat: Float[Array, "n 25"] | None
    known_mask: Bool[Array, "n 25"] | None
    known_values: Float[Array, "n 25"] | None
    root: Float[Array, "4 4"] | None

    def __init__(self, masks, cameras, *, tau_hat=None, known_mask=None, known_values=None, root=None):
        cams, _ = stack_views(cameras, "SilhouetteMotions.cameras")
        masks = jnp.asarray(checked_masks("SilhouetteMotions.masks", masks))
        c = cams.batch_shape[0]
        if masks.ndim != 4 or masks.shape[1] != c:
            raise ValueError(f"SilhouetteMotions.masks: expected shape (n, C={c}, H, W), got {masks.shape}")
        if masks.shape[2:] != (cams.height, cams.width):
            raise ValueError(
                f"SilhouetteMotions.masks: masks of the wrong size {masks.shape[2:]} (H, W); the cameras' images are "
                f"({cams.height}, {cams.width})"
            )
        n = masks.shape[0]
        if tau_hat is None and known_mask is None:
            raise ValueError("SilhouetteMotions: needs tau_hat (known inputs) or known_mask/known_values (driven angles)")
        if (known_mask is None) != (known_values is None):
            raise ValueError("SilhouetteMotions: known_mask and known_values must be given together")
        if tau_hat is not None:
            tau_hat = jnp.asarray(real_floats(tau_hat, "SilhouetteMotions.tau_hat"), masks.dtype)
            if tau_hat.shape != (n, N_DOF):
                raise ValueError(f"SilhouetteMotions.tau_hat: expected shape ({n}, {N_DOF}), got {tau_hat.shape}")
        if known_mask is not None:
            known_mask = jnp.asarray(known_mask)
            known_values = jnp.asarray(real_floats(known_values, "SilhouetteMotions.known_values"), masks.dtype)
            if known_mask.shape != (n, N_DOF) or known_mask.dtype != jnp.bool_:
                raise ValueError(f"SilhouetteMotions.known_mask: expected a bool array of shape ({n}, {N_DOF})")
            if known_values.shape != (n, N_DOF):
                raise ValueError(f"SilhouetteMotions.known_values: expected shape ({n}, {N_DOF}), got {known_values.shape}")
            known_values = jnp.where(known_mask, known_values, 0.0)
        self.masks = masks
        self.cameras = cams
        self.tau_hat = tau_hat
        self.known_mask = known_mask
        self.known_values = known_values
        self.root = None if root is None else jnp.asarray(root)


def motion_postures(dyn: Dynamics, data: SilhouetteMotions) -> Float[Array, "n 25"]:
    """The postures [rad] the model predicts for the inputs / driven angles of `data`."""
    n = data.masks.shape[0]
    tau = jnp.zeros((n, N_DOF), dyn.stiffness.dtype) if data.tau_hat is None else data.tau_hat
    if data.known_mask is None:
        return natural_posture(dyn, tau)
    return complete_posture(dyn, data.known_mask, data.known_values, tau)


class _Layout(eqx.Module):
    """The free parameters ``y = (log K[k_idx], log W[w_idx])`` and the rendering settings; as
    the report's `ParameterMap`, the physical parameters are those logs themselves."""

    k_idx: tuple[int, ...] = eqx.field(static=True)
    w_idx: tuple[int, ...] = eqx.field(static=True)
    size: tuple[int, int] = eqx.field(static=True)
    sigma: float = eqx.field(static=True)
    max_pairs: int | None = eqx.field(static=True)
    names: tuple[str, ...] = eqx.field(static=True)

    @property
    def n_params(self) -> int:
        return len(self.k_idx) + len(self.w_idx)

    def physical_map(self, y):
        return jnp.eye(self.n_params, dtype=jnp.asarray(y).dtype)

    def unpack(self, y, template: Dynamics) -> Dynamics:
        nk = len(self.k_idx)
        k = template.stiffness.astype(y.dtype)
        w = template.gains.astype(y.dtype)
        if self.k_idx:
            k = k.at[jnp.asarray(self.k_idx)].set(jnp.exp(y[:nk]))
        if self.w_idx:
            w = w.at[jnp.asarray(self.w_idx)].set(jnp.exp(y[nk:]))
        return Dynamics(k, template.coupling, w, template.offset, pair_names=template.pair_names, rest=template.rest)


def _residuals(y, args):
    template, hand, data, layout, targets = args
    dyn = layout.unpack(y, template)
    theta = motion_postures(dyn, data)
    verts = hand.posed_vertices(theta, data.root)
    h, w = layout.size
    pred = soft_silhouette(verts, hand.faces, data.cameras, size=(h, w), sigma=layout.sigma, max_pairs=layout.max_pairs)
    return ((REFERENCE_SIZE / math.sqrt(h * w)) * (pred - targets.astype(pred.dtype))).reshape(-1)


@eqx.filter_jit
def _solve(y0, template, hand, data, layout, targets, solver, max_steps, throw):
    sol = optx.least_squares(
        _residuals, solver, y0, args=(template, hand, data, layout, targets), max_steps=max_steps, throw=throw
    )
    r = _residuals(sol.value, (template, hand, data, layout, targets))
    return sol.value, sol.result, sol.stats["num_steps"], 0.5 * jnp.sum(r**2)


@eqx.filter_jit
def _report(y, template, hand, data, layout, targets, threshold):
    # the final round's residuals and their forward Jacobian (p silhouette JVPs, p small)
    args = (template, hand, data, layout, targets)
    r = _residuals(y, args)
    jac = jax.jacfwd(_residuals)(y, args)
    return identifiability(layout, y, jac, r, r.size, None, threshold, residual_unit="scaled px")


class SilhouetteDynamicsFit(eqx.Module):
    """The outcome of `fit_dynamics_silhouettes`.

    **Fields:**

    - `dynamics`: the fitted `Dynamics` (unfitted entries as `initial`).
    - `stiffness_names`, `gain_names`: static names of the fitted entries.
    - `stiffness`: (k,) fitted K of those DOF [N·m/rad]; `gains`: (w,) fitted W.
    - `loss`: () final ``½ Σ r²``; `n_steps`: (); `result`: optimistix RESULTS;
      `converged`: () bool, the solver succeeded, the silhouettes determine every fitted
      parameter (`report.identifiable`) **and** the fitted motions match them (`consistent`).
    - `iou`: (n, C) IoU of the fitted hand's hard silhouette with each mask (NaN where both are
      empty); `consistent`: () bool, none below `fitting.pose_stages.IOU_THRESHOLD` (as
      `fit_pose` reports a view): masks of another hand or another motion fit to no answer.
    - `report`: the `Identifiability` of ``log K`` and ``log W`` (relative standard errors,
      Gauss–Newton at the solution, the noise estimated from the residuals). Pixels of a
      silhouette are not independent observations, so these errors are a lower bound: a
      parameter the motions hardly move still shows as *poorly determined* (its error above
      `threshold`), and its correlation with the parameter it trades against.
    """

    dynamics: Dynamics
    stiffness: Float[Array, " k"]
    gains: Float[Array, " w"]
    loss: Float[Array, ""]
    n_steps: Int[Array, ""]
    result: optx.RESULTS
    converged: Bool[Array, ""]
    report: Identifiability
    iou: Float[Array, "n C"]
    consistent: Bool[Array, ""]
    stiffness_names: tuple[str, ...] = eqx.field(static=True)
    gain_names: tuple[str, ...] = eqx.field(static=True)

    @property
    def status(self) -> str:
        """``"converged"``, ``"not identifiable"``, ``"inconsistent with the masks"``, ``"max
        steps reached"`` or ``"solver failed"`` (as `FitResult.status`)."""
        if not bool(self.report.identifiable):
            return "not identifiable"
        if not bool(self.consistent):
            return "inconsistent with the masks"
        code = self.result._value
        if code == optx.RESULTS.successful._value:
            return "converged"
        steps = (optx.RESULTS.max_steps_reached._value, optx.RESULTS.nonlinear_max_steps_reached._value)
        return "max steps reached" if code in steps else "solver failed"


def _pair_label(dyn: Dynamics, k: int) -> str:
    return f"{dyn.pair_names[k][0]}-{dyn.pair_names[k][1]}" if dyn.pair_names else str(k)


def fit_dynamics_silhouettes(
    initial: Dynamics,
    hand: Hand,
    data: SilhouetteMotions,
    *,
    stiffness: Sequence[str] = (),
    gains: Sequence[str] = (),
    size: int | tuple[int, int] | None = None,
    sigma: float = 0.5,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    max_steps: int = 32,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    max_pairs: int | None = None,
    calibrate: bool = True,
    rounds: int = 2,
    threshold: float = 0.1,
    throw: bool = False,
) -> SilhouetteDynamicsFit:
    """Fit chosen springs K and gains W to multi-view silhouettes of driven motions.

    **Arguments:**

    - `initial`: the starting `Dynamics` (what is not fitted is held at its value).
    - `hand`: the `Hand` whose surface is rendered (its own dynamics are not used).
    - `data`: a `SilhouetteMotions`.
    - `stiffness`: DOF names whose K is fitted (``log`` parametrisation).
    - `gains`: couplings whose W is fitted, named ``"I3x-I4x"`` after `initial.pair_names`.
    - `size`: rendering size (height, width) or int [px], dividing the masks' size (default the
      cameras' own); `sigma`: the soft silhouette's sharpness [px²].
    - `solver`, `max_steps` (per round), `rtol`, `atol`, `max_pairs`, `calibrate`, `throw`: as
      `fit_pose`.
    - `rounds`: solves, each after re-calibrating the soft targets at the current estimate.
    - `threshold`: relative standard error above which the report flags a parameter.

    **Returns:** a `SilhouetteDynamicsFit`.
    """
    if not isinstance(initial, Dynamics):
        raise ValueError(f"initial: expected a jaxhand Dynamics, got {type(initial).__name__}")
    if not isinstance(hand, Hand):
        raise ValueError(f"hand: expected a jaxhand Hand, got {type(hand).__name__}")
    if not isinstance(data, SilhouetteMotions):
        raise ValueError(f"data: expected a SilhouetteMotions, got {type(data).__name__}")
    bad = [n for n in stiffness if n not in DOF_NAMES]
    if bad:
        raise ValueError(f"stiffness: unknown DOF names {bad}")
    labels = [_pair_label(initial, k) for k in range(initial.n_couplings)]
    bad = [n for n in gains if n not in labels]
    if bad:
        raise ValueError(f"gains: unknown couplings {bad}; expected names like {labels[:3]}")
    if not stiffness and not gains:
        raise ValueError("fit_dynamics_silhouettes: name at least one stiffness or gain to fit")
    cams = data.cameras
    big = (cams.height, cams.width)
    if size is None:
        size = big
    elif is_integer(size):
        size = (int(size), int(size) * big[1] // big[0])
    pixels = lambda s: is_integer(s) and s > 0  # noqa: E731
    if not (isinstance(size, (tuple, list)) and len(size) == 2 and all(pixels(s) for s in size)):
        raise ValueError(f"size: expected None, an int or (height, width) positive integers [px], got {size!r}")
    size = tuple(int(s) for s in size)
    if big[0] % size[0] or big[1] % size[1]:
        raise ValueError(f"size: must divide the masks' size {big}, got {size}")
    if not (float(sigma) > 0):
        raise ValueError(f"sigma must be positive [px^2], got {sigma}")
    k_idx = tuple(DOF_NAMES.index(n) for n in stiffness)
    w_idx = tuple(labels.index(n) for n in gains)
    if np.any(np.asarray(initial.stiffness)[list(k_idx)] <= 0) or np.any(np.asarray(initial.gains)[list(w_idx)] <= 0):
        raise ValueError("initial: the fitted stiffnesses and gains must be positive (log parametrisation)")
    if isinstance(threshold, bool) or not (float(threshold) > 0) or not math.isfinite(float(threshold)):
        raise ValueError(f"threshold: expected a finite number > 0, got {threshold!r}")
    names = tuple(f"K[{n}]" for n in stiffness) + tuple(f"W[{n}]" for n in gains)
    layout = _Layout(k_idx, w_idx, size, float(sigma), max_pairs, names)
    dtype = jnp.result_type(initial.stiffness.dtype, float)
    y0 = jnp.concatenate(
        [jnp.log(initial.stiffness[jnp.asarray(k_idx, int)]) if k_idx else jnp.zeros(0, dtype),
         jnp.log(initial.gains[jnp.asarray(w_idx, int)]) if w_idx else jnp.zeros(0, dtype)]
    ).astype(dtype)
    if not is_integer(rounds) or rounds < 1:
        raise ValueError(f"rounds: expected a positive integer, got {rounds!r}")
    if not is_integer(max_steps) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive integer, got {max_steps!r}")
    for name, v in (("rtol", rtol), ("atol", atol)):
        if not is_real_number(v) or not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    if not np.any(np.asarray(data.masks) > 0):
        raise ValueError("data.masks: every mask is empty (no silhouette to fit)")
    if solver is None:
        solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()))
    y, total = y0, 0
    result = loss = targets = None  # set by the first round (rounds >= 1 is checked above)
    for _ in range(rounds if calibrate else 1):
        if calibrate:
            verts0 = hand.posed_vertices(motion_postures(layout.unpack(y, initial), data), data.root)
            targets = calibrated_targets(verts0, hand.faces, cams, data.masks, size, float(sigma), max_pairs)
        else:
            n, c = data.masks.shape[:2]
            targets = pool_masks(data.masks.reshape((n * c,) + big), size).reshape((n, c) + size)
        y, result, steps, loss = _solve(y, initial, hand, data, layout, targets, solver, int(max_steps), throw)
        total += int(steps)
    steps = jnp.asarray(total)
    dyn = layout.unpack(y, initial)
    report = _report(y, initial, hand, data, layout, targets, float(threshold))
    verts = hand.posed_vertices(motion_postures(dyn, data), data.root)
    masks = data.masks >= 0.5
    iou = silhouette_iou(verts, hand.faces, cams, masks, jnp.ones_like(masks), big)
    consistent = ~jnp.any(iou < IOU_THRESHOLD)
    return SilhouetteDynamicsFit(
        dynamics=dyn,
        stiffness=dyn.stiffness[jnp.asarray(k_idx, int)] if k_idx else jnp.zeros(0, dtype),
        gains=dyn.gains[jnp.asarray(w_idx, int)] if w_idx else jnp.zeros(0, dtype),
        loss=loss,
        n_steps=steps,
        result=result,
        converged=(result == optx.RESULTS.successful) & report.identifiable & consistent,
        report=report,
        iou=iou,
        consistent=consistent,
        stiffness_names=tuple(stiffness),
        gain_names=tuple(gains),
    )
