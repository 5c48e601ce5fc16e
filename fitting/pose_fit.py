"""Inverse pose estimation: the posture of a hand from partial information (`fit_pose`).

`fit_pose` estimates the 25 joint angles from any mix of

- known angles (a mask and values; held exactly, as in `jaxhand.complete_posture`),
- silhouettes from 1 to 4 calibrated views (`SilhouetteObs`: masks and `jaxhand.Camera` s),
- 2-D keypoints in pixels per camera with a visibility mask (`Keypoints2DObs`),
- 3-D keypoints (`Keypoints3DObs`, the 25 joints and tips in `Kinematics.keypoints`' WebXR order),

grouped, each with its weight, in an `Observations`. The hand's root (its rigid world transform)
is taken as known (calibrated): only the articulation is estimated.

**Two parametrisations.**

- ``"angles"``: the free variables are the unknown angles, each through a smooth bounded map
  onto its joint range, ``θ_i = lower_i + (upper_i − lower_i) · (1 − cos u_i) / 2`` (unbounded
  DOF: ``θ_i = u_i``; see `bounded_angles` for why not a sigmoid), so every iterate respects
  `hand.limits`. An optional prior ``prior · E(θ)``
  (``E`` = `jaxhand.total_energy` at τ̂ = 0, in residual form ``√K θ`` and ``√W (Aθ − c)``) pulls
  the unobserved DOF toward the rest of the natural posture.
- ``"inputs"``: the free variables are direct inputs τ̂ [N·m] on a chosen set of DOF
  (`input_dofs`; default every DOF that is not known) and the posture is
  ``complete_posture(hand.dynamics, known_mask, known_values, τ̂, limits=hand.limits)``: the
  model's energy is the prior that keeps unobserved fingers natural, and the paper's own
  completion (known angles, τ̂ = 0) is the starting point. An L2 penalty ``½ prior · |τ̂|²`` keeps
  inputs that no observation sees at zero.

**Loss.** ``½ Σ r²`` over residuals of each kind (`PoseFit.losses` holds each term):

- silhouettes: ``√weight · (S − T) · 64 / √(h w)`` per pixel, with ``S`` the `soft_silhouette`
  of the posed surface and ``T`` the target mask (area-averaged to the stage's resolution): the
  term is the mismatched area in pixels of a 64 x 64 image whatever the resolution;
- 2-D keypoints: ``√(weight / n_visible) · (uv − uv_obs)`` [px of the camera's image];
- 3-D keypoints: ``√(weight / n_visible) · (p − p_obs) / 1 mm``;
- prior: as above.

**Solver.** optimistix least squares; the default is ``LevenbergMarquardt`` with the p x p
normal equations (``lineax.Normal(lineax.Cholesky())``), Jacobians in forward mode (p, the
number of free variables, is at most 25 and the residual has up to 4 x 128² entries). The
posture solve of ``"inputs"`` goes through `complete_posture`'s Cholesky factorisation (not
``lineax.linear_solve``), so the forward-mode Jacobian works (the known trap of
``LevenbergMarquardt`` with a residual calling ``lineax.linear_solve`` does not arise; a test
keeps both parametrisations' first step under forward mode).

**Coarse to fine.** With silhouettes, `schedule` lists ``(height_px, sigma_px²)`` stages; each
starts where the last ended. The default (``"auto"``) is ``(32, 2.0), (64, 1.0), (H, 0.25)`` for
H = 128 masks (the stages below H that divide it, then H with sigma 0.25, or 0.5 below 128 px):
blurred low-resolution stages widen the basin (from the rest posture a single sharp stage leaves
fingers in local minima), the last one is sharp.

**Consistency.** After the fit every observation is compared with the fitted posture: the IoU of
the hard (>= 0.5) fitted silhouette with each target, keypoint RMS errors. Views whose camera
does not see the hand, empty masks, and observations that the known angles contradict (a low
IoU, a large keypoint error at the optimum) are listed in `PoseFit.issues` and flagged by
`PoseFit.consistent`; they never raise.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxhand.camera import Camera, project
from jaxhand.equilibrium import complete_posture
from jaxhand.hand import Hand
from jaxhand.silhouette import soft_silhouette
from jaxhand.skeleton import DOF_NAMES, N_DOF

from .bounded_angles import joint_bounds, unbounded_angles
from .observations import Observations
from .pose_residuals import PoseSetup, pose_residuals, residual_terms, theta_from_free
from .silhouette_targets import HARD_SIGMA, calibrated_targets
from .solvers import default_solver

__all__ = ["PoseFit", "fit_pose"]

_MM = 1e-3

# Thresholds of the consistency report.
IOU_THRESHOLD = 0.85
KEYPOINT_2D_THRESHOLD = 5.0  # [px]
KEYPOINT_3D_THRESHOLD = 10.0  # [mm]


class PoseFit(eqx.Module):
    """The outcome of `fit_pose`.

    **Fields:**

    - `theta`: (25,) fitted joint angles [rad].
    - `tau_hat`: (25,) fitted direct inputs [N·m] (``"inputs"``), else None.
    - `losses`: dict term name -> () final ``½ Σ r²`` of that term (``"silhouette"``,
      ``"keypoints_2d"``, ``"keypoints_3d"``, ``"prior"``) at the last stage.
    - `loss`: () their sum.
    - `n_steps`: () solver steps over all stages; `stage_steps`: static tuple per stage.
    - `result`: the optimistix `RESULTS` of the last stage; `converged`: () bool (every stage).
    - `iou`: (C,) IoU of the fitted hard silhouette (soft at sigma 1e-3 px², >= 0.5) with each target (NaN when
      both are empty), or None.
    - `keypoint_rms_px`: () RMS 2-D keypoint error [px] or None; `keypoint_rms_mm`: () RMS 3-D
      keypoint error [mm] or None.
    - `consistent`: bool, no observation issue found; `issues`: static tuple of messages (views
      that do not see the hand, empty masks, observations the known angles contradict, then any
      stage whose solver stopped without converging, which alone leaves `consistent` True and
      `converged` False).
    """

    theta: Float[Array, "25"]
    tau_hat: Float[Array, "25"] | None
    losses: dict
    loss: Float[Array, ""]
    n_steps: Int[Array, ""]
    result: optx.RESULTS
    converged: Bool[Array, ""]
    iou: Float[Array, " C"] | None
    keypoint_rms_px: Float[Array, ""] | None
    keypoint_rms_mm: Float[Array, ""] | None
    stage_steps: tuple[int, ...] = eqx.field(static=True)
    consistent: bool = eqx.field(static=True)
    issues: tuple[str, ...] = eqx.field(static=True)


# ------------------------------------------------------------------------------------------
# The solve


def _default_solver(rtol: float, atol: float) -> optx.AbstractLeastSquaresSolver:
    return default_solver(rtol, atol)


@eqx.filter_jit
def _solve_stage(y0, hand, obs, setup, prior, targets, solver, max_steps, options, throw):
    args = (hand, obs, setup, prior, targets)
    sol = optx.least_squares(pose_residuals, solver, y0, args=args, options=options, max_steps=max_steps, throw=throw)
    terms = residual_terms(sol.value, hand, obs, setup, prior, targets)
    losses = {k: 0.5 * jnp.sum(v**2) for k, v in terms.items()}
    return sol.value, sol.result, sol.stats["num_steps"], losses


def _soft_targets(hand, theta, obs, size, sigma, max_pairs):
    sil = obs.silhouettes
    return calibrated_targets(hand.posed_vertices(theta, obs.root), hand.faces, sil.cameras, sil.masks, size, sigma, max_pairs)


@eqx.filter_jit
def _final_theta(y, hand, obs, setup):
    return theta_from_free(y, hand, obs, setup)


def _resolve_schedule(schedule, obs: Observations):
    if obs.silhouettes is None:
        return [(None, 1.0)]
    big_h, big_w = obs.silhouettes.cameras.height, obs.silhouettes.cameras.width
    if schedule is None or schedule == "auto":
        coarse = [(h, sg) for h, sg in ((32, 2.0), (64, 1.0)) if h < big_h and big_h % h == 0 and (big_w * h) % big_h == 0]
        coarse = [(h, sg) for h, sg in coarse if big_w % (big_w * h // big_h) == 0]
        schedule = coarse + [(big_h, 0.25 if big_h >= 128 else 0.5)]
    out = []
    for stage in schedule:
        try:
            h, sigma = stage
        except (TypeError, ValueError):
            raise ValueError(f"schedule: expected (height_px, sigma_px2) pairs, got {stage!r}") from None
        if isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h < 1 or big_h % h or (big_w * h) % big_h:
            raise ValueError(
                f"schedule: a stage's height must divide the masks' height {big_h} (and scale the width {big_w} "
                f"to an integer that divides it), got {h!r}"
            )
        w = big_w * h // big_h
        if big_w % w:
            raise ValueError(f"schedule: stage width {w} does not divide the masks' width {big_w}")
        if not (float(sigma) > 0 and math.isfinite(float(sigma))):
            raise ValueError(f"schedule: sigma must be positive and finite [px^2], got {sigma!r}")
        out.append(((int(h), int(w)), float(sigma)))
    if not out:
        raise ValueError("schedule: expected at least one stage")
    return out


def _visible_fraction(hand: Hand, theta, root, cams: Camera):
    """Per view: the fraction of posed vertices that project inside the image, in front."""
    v = hand.posed_vertices(theta, root)

    def one(c):
        uv, z = project(c, v)
        inside = (z > c.near) & (z < c.far) & (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        return jnp.mean(inside.astype(v.dtype))

    return np.asarray(jax.vmap(one)(cams))


def fit_pose(
    hand: Hand,
    observations: Observations,
    *,
    parametrisation: Literal["angles", "inputs"] = "angles",
    init: ArrayLike | None = None,
    input_dofs: Sequence[str] | None = None,
    prior: float | None = None,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    schedule: Sequence[tuple[int, float]] | str | None = "auto",
    max_steps: int = 64,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    options: dict | None = None,
    max_pairs: int | None = None,
    calibrate: bool = True,
    throw: bool = False,
) -> PoseFit:
    """Estimate a hand's posture from partial observations (see the module docstring).

    **Arguments:**

    - `hand`: the `Hand` (skeleton, dynamics, limits, surface).
    - `observations`: an `Observations` (known angles, silhouettes, 2-D / 3-D keypoints, root).
    - `parametrisation`: ``"angles"`` (bounded angles of the unknown DOF) or ``"inputs"``
      (direct inputs τ̂ on `input_dofs` through `complete_posture`).
    - `init`: ``"angles"``: an initial posture (25,) [rad] (default: the energy completion of the
      known angles, `complete_posture` at τ̂ = 0); ``"inputs"``: initial τ̂ (25,) [N·m] (default 0).
    - `input_dofs`: ``"inputs"`` only: names of the DOF that carry free inputs (default every
      DOF that is not known).
    - `prior`: weight of the prior (``"angles"``: ``prior · E(θ)``, default 1e-3; ``"inputs"``:
      ``½ prior · |τ̂|²``, default 1e-3).
    - `solver`: an optimistix least-squares solver (default Levenberg–Marquardt, see above).
    - `schedule`: ``"auto"`` or a list of ``(height_px, sigma_px²)`` silhouette stages (see the
      module docstring).
    - `max_steps`: solver steps per stage; `rtol`, `atol`: tolerances of the default solver.
    - `options`: passed to `optimistix.least_squares` (e.g. ``{"jac": "bwd"}``).
    - `max_pairs`: passed to `soft_silhouette` (default: its own).
    - `calibrate`: compare the soft silhouette with soft targets built from the target masks
      through the edge profile of the model's own soft silhouette at the start of each stage
      (see `_soft_targets`; removes the soft silhouette's dilation bias). False compares with
      the (area-averaged) masks themselves.
    - `throw`: raise if the solver fails (else it is reported in the result).

    **Returns:** a `PoseFit`.

    **Raises:** `ValueError` for a wrong option, an `init` of the wrong shape, unknown DOF names
    or a bad schedule (masks of the wrong size raise when the `SilhouetteObs` is built).
    """
    if not isinstance(hand, Hand):
        raise ValueError(f"hand: expected a jaxhand Hand, got {type(hand).__name__}")
    if not isinstance(observations, Observations):
        raise ValueError(f"observations: expected an Observations, got {type(observations).__name__}")
    if parametrisation not in ("angles", "inputs"):
        raise ValueError(f"parametrisation: expected 'angles' or 'inputs', got {parametrisation!r}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps: expected a positive integer, got {max_steps!r}")
    if solver is None:
        solver = _default_solver(rtol, atol)
    elif not isinstance(solver, optx.AbstractLeastSquaresSolver):
        raise ValueError(f"solver: expected an optimistix least-squares solver, got {type(solver).__name__}")
    obs = observations
    dtype = jnp.result_type(hand.skeleton.offsets.dtype, float)
    known = np.asarray(obs.known_mask)
    if parametrisation == "angles":
        if input_dofs is not None:
            raise ValueError("input_dofs: applies to parametrisation='inputs' only")
        free = tuple(int(i) for i in np.flatnonzero(~known))
    else:
        if input_dofs is None:
            free = tuple(int(i) for i in np.flatnonzero(~known))
        else:
            unknown = [n for n in input_dofs if n not in DOF_NAMES]
            if unknown:
                raise ValueError(f"input_dofs: unknown DOF names {unknown}; expected names from DOF_NAMES")
            free = tuple(sorted({DOF_NAMES.index(n) for n in input_dofs}))
    prior = 1e-3 if prior is None else float(prior)
    if not (prior >= 0 and math.isfinite(prior)):
        raise ValueError(f"prior: expected a non-negative finite weight, got {prior!r}")
    idx = np.asarray(free, int)
    if init is not None:
        init = jnp.asarray(init, dtype)
        if init.shape != (N_DOF,):
            what = "angles [rad]" if parametrisation == "angles" else "tau_hat [N·m]"
            raise ValueError(f"init: expected shape ({N_DOF},) ({what}), got {init.shape}")
        if not bool(jnp.all(jnp.isfinite(init))):
            raise ValueError("init: contains NaN or inf")
    if parametrisation == "angles":
        if init is None:
            init = complete_posture(hand.dynamics, obs.known_mask, obs.known_values.astype(dtype), limits=hand.limits)
        lower, upper = joint_bounds(hand, dtype)
        y = unbounded_angles(init, lower, upper)[idx] if free else jnp.zeros(0, dtype)
    else:
        y = (jnp.zeros(N_DOF, dtype) if init is None else init)[idx]
    options = {} if options is None else dict(options)
    stages = _resolve_schedule(schedule, obs)

    issues: list[str] = []
    if obs.silhouettes is not None:
        sil = obs.silhouettes
        setup0 = PoseSetup(parametrisation, free, None, 1.0, None)
        theta0 = _final_theta(y, hand, obs, setup0)
        frac = _visible_fraction(hand, theta0, obs.root, sil.cameras)
        area = np.asarray(jnp.sum(sil.masks, axis=(-2, -1)))
        for k in range(len(frac)):
            if frac[k] == 0:
                issues.append(f"silhouette view {k}: the camera does not see the hand (no vertex projects into its image)")
            elif frac[k] < 0.5:
                issues.append(f"silhouette view {k}: the camera sees only {100 * frac[k]:.0f}% of the hand's vertices")
            if area[k] == 0:
                issues.append(f"silhouette view {k}: the target mask is empty")

    total_steps, stage_steps, converged, solver_issues = 0, [], True, []
    result, losses = optx.RESULTS.successful, {}
    if free:
        for size, sigma in stages:
            setup = PoseSetup(parametrisation, free, size, sigma, max_pairs)
            targets = None
            if obs.silhouettes is not None and calibrate:
                theta_now = _final_theta(y, hand, obs, setup)
                targets = _soft_targets(hand, theta_now, obs, size, sigma, max_pairs)
            y, result, steps, losses = _solve_stage(
                y, hand, obs, setup, jnp.asarray(prior, dtype), targets, solver, int(max_steps), options, throw
            )
            stage_steps.append(int(steps))
            total_steps += int(steps)
            ok = bool(result == optx.RESULTS.successful)
            converged &= ok
            if not ok:
                solver_issues.append(
                    f"solver stage {size} px, sigma {sigma}: {optx.RESULTS[result]} "
                    f"after {int(steps)} steps"
                )
    setup = PoseSetup(parametrisation, free, stages[-1][0], stages[-1][1], max_pairs)
    if not free:
        losses = {k: 0.5 * jnp.sum(v**2) for k, v in residual_terms(y, hand, obs, setup, jnp.asarray(prior, dtype)).items()}
    theta = _final_theta(y, hand, obs, setup)
    tau = None
    if parametrisation == "inputs":
        tau = jnp.zeros(N_DOF, dtype).at[jnp.asarray(idx, jnp.int32)].set(y) if free else jnp.zeros(N_DOF, dtype)

    iou = rms_px = rms_mm = None
    if obs.silhouettes is not None:
        sil = obs.silhouettes
        iou = _iou(hand, theta, obs)
        for k, value in enumerate(np.asarray(iou)):
            if np.isfinite(value) and value < IOU_THRESHOLD and not any(m.startswith(f"silhouette view {k}:") for m in issues):
                issues.append(
                    f"silhouette view {k}: IoU {value:.3f} of the fitted posture with the target (< {IOU_THRESHOLD}); "
                    "the observations contradict each other or the known angles"
                )
    if obs.keypoints_2d is not None or obs.keypoints_3d is not None:
        kp = hand.kinematics(theta, obs.root).keypoints
        if obs.keypoints_2d is not None:
            k2 = obs.keypoints_2d
            uv = jax.vmap(lambda c: project(c, kp)[0])(k2.cameras)
            err2 = jnp.sum(jnp.where(k2.visible[..., None], uv - k2.pixels, 0.0) ** 2, axis=-1)
            rms_px = jnp.sqrt(jnp.sum(err2) / jnp.maximum(jnp.sum(k2.visible), 1))
            if float(rms_px) > KEYPOINT_2D_THRESHOLD:
                issues.append(f"keypoints_2d: RMS error {float(rms_px):.2f} px at the optimum (> {KEYPOINT_2D_THRESHOLD} px)")
        if obs.keypoints_3d is not None:
            k3 = obs.keypoints_3d
            err3 = jnp.sum(jnp.where(k3.visible[:, None], kp - k3.points, 0.0) ** 2, axis=-1)
            rms_mm = jnp.sqrt(jnp.sum(err3) / jnp.maximum(jnp.sum(k3.visible), 1)) / _MM
            if float(rms_mm) > KEYPOINT_3D_THRESHOLD:
                issues.append(f"keypoints_3d: RMS error {float(rms_mm):.2f} mm at the optimum (> {KEYPOINT_3D_THRESHOLD} mm)")
    loss = sum(losses.values()) if losses else jnp.zeros((), dtype)
    return PoseFit(
        theta=theta,
        tau_hat=tau,
        losses=losses,
        loss=jnp.asarray(loss),
        n_steps=jnp.asarray(total_steps),
        result=result,
        converged=jnp.asarray(converged),
        iou=iou,
        keypoint_rms_px=rms_px,
        keypoint_rms_mm=rms_mm,
        stage_steps=tuple(stage_steps),
        consistent=not issues,
        issues=tuple(issues + solver_issues),
    )


@eqx.filter_jit
def _iou_jit(vertices, faces, cams, masks, size):
    """IoU of the hard (sigma = HARD_SIGMA) silhouette with each target mask: one compilation
    per image size, whatever the fit's schedule."""
    pred = soft_silhouette(vertices, faces, cams, size=size, sigma=HARD_SIGMA) >= 0.5
    target = masks >= 0.5
    inter = jnp.sum(pred & target, axis=(-2, -1))
    union = jnp.sum(pred | target, axis=(-2, -1))
    return jnp.where(union > 0, inter / jnp.maximum(union, 1), jnp.nan)


def _iou(hand, theta, obs):
    sil = obs.silhouettes
    size = (sil.cameras.height, sil.cameras.width)
    return _iou_jit(hand.posed_vertices(theta, obs.root), hand.faces, sil.cameras, sil.masks, size)
