"""Inverse pose estimation: the posture of a hand from partial information (`fit_pose`).

`fit_pose` estimates the 25 joint angles, and on request the hand's rigid placement (its root)
and size, from any mix of

- known angles (a mask and values; held exactly, as in `jaxhand.complete_posture`),
- silhouettes from 1 to 4 calibrated views (`SilhouetteObs`: masks and `jaxhand.Camera` s),
- 2-D keypoints in pixels per camera (`Keypoints2DObs`),
- 3-D keypoints (`Keypoints3DObs`),

grouped, each with its weight, in an `Observations`. Keypoints come in a named convention
(`jaxhand.fitting.keypoint_conventions`: our WebXR order, MediaPipe's and OpenPose's 21
landmarks, MANO's joints), each landmark mapped to a point of the model with a calibrated
offset, and may carry per-landmark confidences and noise levels. Keypoint arrays may hold a
batch of frames: every frame is fitted in one compiled program (see `fit_pose`'s Returns), at
a bucketed batch size (`pose_keypoints.batch_bucket`), so batches of nearby sizes (videos of different
lengths) share it. A fresh process's first fit compiles that program alone: the observations
are checked and shaped on the host, the start posture is completed inside the program, and the
traced program is stored (`jaxhand.program_store`), so a later process loads it untraced.

**The keypoint objective is a posterior.** Each landmark's error is divided by its noise level
σ (pixels in 2-D, metres in 3-D; given, else the convention's calibrated level times the
frame's landmark spread (`KeypointConvention.noise`), else estimated per frame from the
residuals), so

    ½ Σ_l ρ(c_l |e_l|² / σ_l²)  +  E(θ) / T  [+ ½ (log s / σ_s)²  + ½ Σ_b (log b_b / σ_b)²]

is the negative log posterior of the posture under the Gaussian prior ``exp(−E(θ)/T)`` (``E`` =
`jaxhand.dynamics.total_energy` at τ̂ = 0, T the prior's temperature) and landmark noise that is Gaussian
for ``ρ(s) = s`` and heavier-tailed for the robust losses (`jaxhand.fitting.robust`; default
Cauchy, so that a few wrong landmarks cannot bend the hand), ``c_l`` the landmark's
confidence. The minimiser is the maximum a posteriori posture. By default the prior's tails are
widened: ``E(θ)/T`` becomes the cost of a multivariate Student-t with the Gaussian's mean and
scale, ``(ν + d)/2 · log(1 + 2 (E(θ) − E_min) / (ν T))`` over the d unknown angles (``ν`` =
`PRIOR_DOF`, `fit_pose`'s ``prior_dof``), so that a posture far from daily use is not bent back
toward it (``prior_dof=np.inf`` keeps the Gaussian). Its solver is
`jaxhand.fitting.keypoint_solver` (a box-constrained Levenberg-Marquardt over the angles
within the joint limits, the root and the shape, with analytic Jacobians).

**How sure the fit is.** A keypoint fit also returns the Laplace approximation of that
posterior about its optimum, the inverse of its Gauss-Newton matrix: each angle's standard
deviation (`PoseFit.theta_sd`), the root rotation's covariance (`root_rotation_cov`, with
`root_rotation_sd_deg` its least determined axis) and the size factor's (`scale_sd`). Under
independent landmark noise it is calibrated: fits repeated over fresh noise spread as it says
(tests/test_pose_uncertainty.py), and on exact projected joints with 4% noise 92% of the root
errors lie inside its 95% region. A detector's errors are not independent (one bias moves
several landmarks): on MediaPipe's landmarks 55% do. A convention calibrated for a detector
therefore carries factors that widen the spread to what its errors showed on paired data
(`KeypointConvention.spread`, measured by `calibrate_spread`; ``"mediapipe21"``: root x2.6,
angles x1.8, after which 95% of held-out root errors lie inside,
`benchmarks/results/real_observations.md`). The Student-t prior enters with its reweighted
curvature (the Gaussian's times ``(ν + d)/(ν + m²)``), angles held at a joint limit as if the
limit were not there. Fits with silhouette or input stages report None.

**Root and shape.**

- ``root="known"``: ``observations.root`` (default identity) is the hand's rigid transform.
- ``root="estimate"``: the rigid transform is fitted too, started in closed form from the palm
  landmarks (3-D: weighted Kabsch; 2-D: a perspective-n-point solve in the view that sees most
  of them, `jaxhand.fitting.pnp`). Needs keypoints.
- ``shape="known"``: the hand's skeleton as given. ``"scale"``: one size factor ``s`` about the
  wrist (a weak log-normal prior, σ_s = 8%: adult hands vary by about that much). ``"bones"``:
  the size factor and a factor per bone (`jaxhand.skeleton.BONE_NAMES`) with a log-normal prior
  toward 1 (σ_b = 10%), so bones that no landmark sees stay at the default proportions.

**What one view determines.** 3-D keypoints determine the root, the size and every bone with
two observed ends. Several calibrated views determine them too (by triangulation). One view
with the root known determines the size (the distance is known). One view with the root
estimated and the shape known determines the distance from the hand's apparent size. One view
with both the root and the size unknown does not: a hand twice as large twice as far projects
to exactly the same pixels (it is the hand scaled about the camera's centre, every point on its
own ray: perspective does not separate them), so only size / distance is determined, and the
size prior (σ_s) alone settles the rest: ``shape="scale"`` returns the prior's size, 1, whatever
the hand's size, and the fitted depth is off by the hand's size factor. Fingers that flex toward
or away from a single camera are told apart by the prior and the joint limits only.

**Silhouettes and direct inputs** (optimistix stages, as before keypoints had their own
solver).

- ``parametrisation="angles"``: the free variables are the unknown angles, each through a smooth
  bounded map onto its joint range (`bounded_angles`), with the prior ``prior · E(θ)``.
- ``"inputs"``: direct inputs τ̂ [N·m] on `input_dofs` through `complete_posture`, with the
  same prior ``prior · E(θ(τ̂))``.
- silhouette-only fits are posteriors too: the silhouette term below counts mismatched area in
  pixels of a 64 x 64 image, each with noise `pose_residuals.SILHOUETTE_NOISE` (σ), so the prior's default
  weight is ``σ² / T`` (the objective times σ² is the negative log posterior under
  ``exp(−E(θ)/T)``). Keypoint fits ("angles") weigh it ``1 / T``, their silhouettes (if any)
  divided by σ like the keypoints by theirs, and weighed up by `pose_stages.KEYPOINT_SILHOUETTE_GAIN`
  unless the landmarks' noise level is given (a detector's landmark errors are not
  independent); other "inputs" fits 1e-3.
- silhouettes: ``√weight · (S − T) · 64 / √(h w)`` per pixel (`soft_silhouette` against the
  target mask at the stage's resolution): the mismatched area in pixels of a 64 x 64 image;
  coarse-to-fine `schedule` ``(height_px, sigma_px²)``, default ``(32, 1.0), (64, 0.5), (H, 0.25)``
  for H = 128 masks (the stages below H that divide it, then H with sigma 0.25, or 0.5 below 128).
  With keypoints the default is one stage, ``(H, KEYPOINT_START_SIGMA)``: the keypoint fit starts
  it within a few pixels of the answer, where coarse stages gain nothing.
- With keypoints too, the keypoint fit runs first (it places the root and size and estimates the
  noise levels and the robust weights), then the stages refine the angles, and with
  ``root="estimate"`` the root with them (a rotation and a translation from the keypoint fit's,
  `pose_residuals.root_from_free`), the size, noise levels and weights held. A hand mask then
  corrects the root that one view of a detector's landmarks leaves tilted (figures in
  ``benchmarks/results/real_observations.md``).
- **Edge offsets.** A segmentation model's mask may lie outside or inside the hand's outline by
  about the same distance everywhere (its edge is off, not its shape). With
  ``SilhouetteObs(edge_sigma=σ_e)`` [px of the masks] every stage fits one offset per view with
  the posture, under a Gaussian prior ½ (d / σ_e)²: each target's contour moves out by d along a
  smooth edge (`jaxhand.fitting.silhouette_targets.EdgeTargets`), reported as
  ``PoseFit.edge_offset``; the consistency report's IoU then compares the fit with the outline
  it read (the mask's edge moved in by d). It pays for masks whose edge is off by pixels
  (MediaPipe's landmarks with a 128 px mask dilated or eroded 2 px, ``edge_sigma=0.5``, 60
  frames: the angles 9.3 and 9.5 deg off without, 7.7 and 6.7 with it; the root 8.9 and 6.3
  against 8.4 and 4.8). On a good mask it costs: the palm's tilt, which one view sees only as
  a change of the outline's width well below a pixel, trades against the offset (a
  segmentation model's mask, IoU 0.98: the root 4.0 deg off without, 5.2 with), so it is off
  by default (``edge_sigma=0``). Where one segmentation errs alike in every frame (a video),
  fit the offset on a few frames and give their median to every frame
  (``SilhouetteObs(edge_offset=)``, the targets moved, nothing more fitted; with `edge_sigma` it
  is the prior's mean): one number for all frames no longer trades against each frame's tilt
  (the median of 10 frames' offsets given to all 60: eroded masks 4.3 deg root, 6.5 deg angles,
  against 3.5 and 5.7 with the render's own; dilated 7.3 and 7.8). An offset of a fraction of
  a pixel is better left at 0: the segmentation model's median, -0.2 px, given to every frame,
  costs 1.3 deg of root (5.3 against 4.0).
  Solver: ``LevenbergMarquardt`` with the p x p normal equations, Jacobians in forward mode; the
  ``"inputs"`` posture solve goes through `complete_posture`'s Cholesky factorisation, so the
  forward-mode Jacobian works (a test keeps it so).
- **Pixels a mask does not speak for.** A segmentation model's mask of a hand goes on up the
  forearm, which the model lacks; an object may hide part of the hand. ``SilhouetteObs(valid=)``
  marks the pixels to compare; the others count neither in the target nor in the model (the
  stage's residual weight is the share of valid mask pixels in each of its pixels), nor in the
  IoU report. `jaxhand.fitting.forearm_cut` draws the pixels on the fingers' side of the wrist
  from the landmarks.

**Consistency.** After the fit every observation is compared with the fitted posture (the IoU of
the hard fitted silhouette with each target, keypoint errors, the depth of the fitted landmarks
in each camera). Views whose camera does not see the hand, empty masks, frames without a visible
keypoint, observations that all have weight 0 (they do not enter the fit), a root that too few
keypoints determine, observations that contradict the model or the known angles, many rejected
landmarks: each is listed in `PoseFit.issues` and flags the frame; they never raise. A frame
with no data that can support its answer is never ``converged``.

**The steps**, each in its module: the options checked and resolved and the start
(`jaxhand.fitting.pose_plan`), the keypoint fit of every frame (`jaxhand.fitting.pose_keypoints`),
the optimistix stages of one posture (`jaxhand.fitting.pose_stages`), each with the report of
what its answer says about the observations; this module runs them and gathers the `PoseFit`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from jaxhand._numbers import is_real_number
from jaxhand.compilation_cache import on_device
from jaxhand.hand import Hand
from jaxhand.kinematics import rest_transforms, rigid_inverse
from jaxhand.skeleton import N_BONES, N_DOF, Skeleton
from jaxhand.skinning import skin
from jaxhand.surface import Surface

from . import keypoint_solver
from .keypoint_solver import KeypointSolution
from .observations import Observations
from .pose_keypoints import KEYPOINT_MAX_STEPS, fit_keypoints, keypoint_report
from .pose_plan import PRIOR_DOF, RELAXED_INPUT, PosePlan, initial_start, keypoint_start, prepare_plan
from .pose_residuals import MM, edge_offsets_from_free, residual_terms
from .pose_stages import (
    final_theta,
    held_keypoints,
    silhouette_precheck,
    silhouette_report,
    solve_stages,
    stage_keypoint_check,
    stage_root,
    stage_setup,
    stage_start,
)
from .robust import DEFAULT_SCALE

__all__ = ["PoseFit", "fit_pose", "RELAXED_INPUT"]


class Posterior(eqx.Module):
    """A keypoint fit's posterior about its optimum, kept until its spread is read (`PoseFit`'s
    `theta_sd`, `root_rotation_cov`, `scale_sd`): the solver's final Gauss-Newton matrices,
    which angles were known, the size factors and the convention's widening factors."""

    hessian: np.ndarray  # (B, P, P), `keypoint_solver.KeypointSolution.posterior_h`
    known: np.ndarray  # (B, 25) bool
    scale: np.ndarray  # (B,) the fitted size factors
    widen: np.ndarray  # (3,) root, angles, size (`KeypointConvention.spread`)
    batch: tuple[int, ...] = eqx.field(static=True)
    root: str = eqx.field(static=True)
    shape: str = eqx.field(static=True)
    unwidened: tuple | None = None  # `keypoint_solver.posterior_spread`'s answer, where the report needed it already

    @functools.cached_property
    def spread(self) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """``(theta_sd (*batch, 25), root_rotation_cov (*batch, 3, 3) or None, scale_sd (*batch,)
        or None)``, widened; computed once, on first reading."""
        raw = self.unwidened
        if raw is None:
            raw = keypoint_solver.posterior_spread(self.hessian, self.known, root=self.root, shape=self.shape)
        sd, cov, log_s = raw
        b = tuple(self.batch)
        f_root, f_angles, f_size = (float(x) for x in self.widen)
        return (
            (f_angles * sd).reshape(b + (N_DOF,)),
            None if cov is None else (f_root**2 * cov).reshape(b + (3, 3)),
            None if log_s is None else (f_size * log_s * self.scale).reshape(b),
        )


class PoseFit(eqx.Module):
    """The outcome of `fit_pose`. Array fields have the observations' batch shape (*batch)
    in front, () for one posture.

    **Fields:**

    - `theta`: (*batch, 25) fitted joint angles [rad].
    - `root`: (*batch, 4, 4) the hand's rigid world transform (fitted with ``root="estimate"``,
      else the known one).
    - `scale`: (*batch,) the size factor about the wrist (1 with ``shape="known"``).
    - `bone_scales`: (*batch, 24) per-bone factors in `BONE_NAMES` order, the size included
      (``shape="bones"``), else None.
    - `skeleton`: the fitted `Skeleton` (its leaves batched like the frames), for
      `forward_kinematics` with `root`; see also `fitted_hand`.
    - `tau_hat`: (25,) fitted direct inputs [N·m] (``"inputs"``), else None.
    - `losses`: dict term name -> (*batch,) ``½ Σ r²`` of that term (keypoint fits: the robust
      data term ``"keypoints"`` and ``"prior"``; stages: ``"silhouette"``, ``"keypoints_2d"``,
      ``"keypoints_3d"``, ``"prior"``); `loss`: (*batch,) their sum.
    - `noise_px`, `noise_mm`: (*batch,) the 2-D [px] and 3-D [mm] noise levels the fit used
      (estimated, or the mean of the given or calibrated ones over the landmarks seen), or None.
    - `keypoint_weights_2d`: (*batch, C, L) the robust loss's final weight of each landmark (1 a
      full inlier, near 0 rejected), or None; `keypoint_weights_3d`: (*batch, L) or None.
    - `n_steps`: (*batch,) solver steps; `stage_steps`: static tuple per optimistix stage.
    - `result`: the optimistix `RESULTS` of the last stage (keypoint fits: successful or
      max_steps_reached); `converged`: (*batch,) bool.
    - `iou`: (C,) IoU of the fitted hard silhouette with each target (its edge moved by
      `edge_offset` where that is fitted; NaN when both are empty), or None.
    - `edge_offset`: (C,) [px of the masks] each view's fitted edge offset (> 0: the mask lies
      outside the fitted hand's outline, as a dilated mask does), where
      `SilhouetteObs.edge_sigma` > 0; the given `SilhouetteObs.edge_offset` where it is
      nonzero and not fitted; else None.
    - `keypoint_rms_px`: (*batch,) RMS 2-D error [px] over visible landmarks, or None;
      `keypoint_rms_mm`: (*batch,) RMS 3-D error [mm], or None.
    - `theta_sd`: (*batch, 25) [rad] each angle's posterior standard deviation (0 for known
      angles), `root_rotation_cov`: (*batch, 3, 3) [rad²] the root rotation's posterior
      covariance about the world axes (``root="estimate"``), `scale_sd`: (*batch,) the size
      factor's (``shape="scale"`` or ``"bones"``): the Laplace approximation about the fit (the
      inverse Gauss-Newton matrix of its data, robust weights, noise levels and prior), for
      keypoint fits; None otherwise (a fit with silhouette or input stages) or where not
      estimated. `root_rotation_sd_deg` reads the worst axis off the covariance. NumPy arrays,
      computed once, when first read (a batched inverse: about 25 ms for 1,024 frames), from `posterior`.
    - `frame_consistent`: (*batch,) bool, no observation issue in that frame.
    - `consistent`: bool, every frame consistent; `issues`: static tuple of messages (observation
      issues, then solver stages that stopped without converging, which alone leave
      `consistent` True and `converged` False).
    """

    theta: Float[Array, "*batch 25"]
    root: Float[Array, "*batch 4 4"]
    scale: Float[Array, " *batch"]
    bone_scales: Float[Array, "*batch 24"] | None
    skeleton: Skeleton
    tau_hat: Float[Array, "25"] | None
    losses: dict
    loss: Float[Array, " *batch"]
    noise_px: Float[Array, " *batch"] | None
    noise_mm: Float[Array, " *batch"] | None
    keypoint_weights_2d: Float[Array, "*batch C L"] | None
    keypoint_weights_3d: Float[Array, "*batch L"] | None
    n_steps: Int[Array, " *batch"]
    result: optx.RESULTS
    converged: Bool[Array, " *batch"]
    iou: Float[Array, " C"] | None
    edge_offset: Float[Array, " C"] | None
    keypoint_rms_px: Float[Array, " *batch"] | None
    keypoint_rms_mm: Float[Array, " *batch"] | None
    frame_consistent: Bool[Array, " *batch"]
    posterior: Posterior | None = None
    stage_steps: tuple[int, ...] = eqx.field(static=True, default=())
    consistent: bool = eqx.field(static=True, default=True)
    issues: tuple[str, ...] = eqx.field(static=True, default=())

    @property
    def theta_sd(self) -> np.ndarray | None:
        return None if self.posterior is None else self.posterior.spread[0]

    @property
    def root_rotation_cov(self) -> np.ndarray | None:
        return None if self.posterior is None else self.posterior.spread[1]

    @property
    def scale_sd(self) -> np.ndarray | None:
        return None if self.posterior is None else self.posterior.spread[2]

    @property
    def root_rotation_sd_deg(self) -> np.ndarray | None:
        """(*batch,) [deg] the root rotation's posterior standard deviation about its least
        determined axis (the square root of `root_rotation_cov`'s largest eigenvalue), or None."""
        if self.root_rotation_cov is None:
            return None
        return np.degrees(np.sqrt(np.maximum(np.linalg.eigvalsh(np.asarray(self.root_rotation_cov))[..., -1], 0.0)))

    def fitted_hand(self, hand: Hand) -> Hand:
        """`hand` with the fitted skeleton, its rest surface carried along by its joint frames
        (each vertex follows its skinning weights' frames from the old rest pose to the new):
        ``fit.fitted_hand(hand).pose(fit.theta, fit.root)`` is the fitted hand. One frame only."""
        if self.theta.ndim != 1:
            raise ValueError("fitted_hand: one frame only (index a batched PoseFit's fields, or fit frames one by one)")
        return _reshaped_hand(hand, self.skeleton)


def _reshaped_hand(hand: Hand, skeleton: Skeleton) -> Hand:
    moves = rest_transforms(skeleton) @ rigid_inverse(rest_transforms(hand.skeleton))
    vertices = skin(hand.surface, moves)
    surface = Surface(vertices, hand.surface.faces, hand.surface.weights)
    return Hand(skeleton, hand.dynamics, hand.limits, surface)


# ------------------------------------------------------------------------------------------
# fit_pose


def fit_pose(
    hand: Hand,
    observations: Observations,
    *,
    root: Literal["known", "estimate"] = "known",
    shape: Literal["known", "scale", "bones"] = "known",
    parametrisation: Literal["angles", "inputs"] = "angles",
    init: ArrayLike | None = None,
    input_dofs: Sequence[str] | None = None,
    prior: float | None = None,
    temperature: float | None = None,
    loss: str = "cauchy",
    robust_scale: float = DEFAULT_SCALE,
    size_sigma: float = 0.08,
    bone_sigma: float = 0.1,
    noise_rounds: int = 2,
    prior_dof: float = PRIOR_DOF,
    solver: optx.AbstractLeastSquaresSolver | None = None,
    schedule: Sequence[tuple[int, float]] | str | None = "auto",
    max_steps: int | None = None,
    rtol: float = 1e-5,
    atol: float = 1e-5,
    options: dict | None = None,
    max_pairs: int | None = None,
    calibrate: bool = True,
    throw: bool = False,
) -> PoseFit:
    """Estimate a hand's posture (and root and size) from partial observations (see the module
    docstring).

    **Arguments:**

    - `hand`: the `Hand` (skeleton, dynamics, limits, surface).
    - `observations`: an `Observations` (known angles, silhouettes, 2-D / 3-D keypoints, root);
      keypoint arrays may carry leading frame axes (keypoints only then).
    - `root`: ``"known"`` (``observations.root``, default identity) or ``"estimate"`` (by the
      keypoint fit, then refined with the posture in the optimistix stages, if any).
    - `shape`: ``"known"``, ``"scale"`` (one size factor) or ``"bones"`` (per-bone factors).
    - `parametrisation`: ``"angles"`` or ``"inputs"`` (direct inputs τ̂ on `input_dofs` through
      `complete_posture`; optimistix stages).
    - `init`: ``"angles"``: the starting posture (25,) or (*batch, 25) [rad] (default: the
      completion of the known angles, under `RELAXED_INPUT` on each flexion when keypoints
      are observed); ``"inputs"``: initial τ̂ (25,) [N·m] (default 0).
    - `input_dofs`: ``"inputs"`` only: the DOF that carry free inputs (default every unknown DOF).
    - `prior`, `temperature`: the prior's weight; give at most one. With keypoints the weight of
      E(θ) is ``1 / temperature`` (default: the core's calibrated temperature, else
      `DEFAULT_TEMPERATURE`), which makes the objective the posterior; `prior` sets that weight
      directly. Silhouette-only fits: ``prior · E(θ)``, default ``SILHOUETTE_NOISE² /
      temperature`` (the posterior, see the module docstring). Other ``"inputs"`` fits: default
      1e-3.
    - `loss`: the keypoints' robust loss, ``"cauchy"`` (default), ``"geman-mcclure"`` or ``"l2"``;
      `robust_scale`: its scale in noise levels (default `DEFAULT_SCALE`). A robust loss treats
      what the model cannot explain as outliers: for keypoints without outliers whose hand our
      joints fit only within several noise levels (a tracker's joints, whose skeleton is not
      ours), use ``"l2"``. On 110 Quest-tracked poses at their 1 mm rounding, the Cauchy loss
      leaves a joint more than 10 mm off in 17 (the worst 16 mm), least squares in 4 (12 mm);
      under the Gaussian prior (``prior_dof=np.inf``) the Cauchy loss gave up a fingertip
      instead (83 mm) (benchmarks/real_observations.py).
    - `size_sigma`, `bone_sigma`: the log-normal priors' widths of the size and bone factors.
    - `noise_rounds`: solves with the noise levels re-estimated in between (keypoints without
      given noise levels).
    - `prior_dof`: the keypoint fits' posture prior is a Student-t with this many degrees of
      freedom and the Gaussian's scale (default `PRIOR_DOF`, which says why; `np.inf`: the
      Gaussian ``E(θ)/T``).
    - `solver`: an optimistix least-squares solver for the stages (default Levenberg-Marquardt;
      with silhouettes `jaxhand.fitting.silhouette_solver.StageLevenbergMarquardt`, whose coarse
      stages end once a step gains less than `silhouette_solver.STAGE_FTOL` of the loss).
    - `schedule`: ``"auto"`` or ``(height_px, sigma_px²)`` silhouette stages.
    - `max_steps`: solver steps per stage (default `pose_stages.STAGE_MAX_STEPS`, or
      `pose_stages.KEYPOINT_STAGE_MAX_STEPS` after a keypoint fit) or per keypoint round (default
      `pose_keypoints.KEYPOINT_MAX_STEPS`); `rtol`, `atol`: the stages' default solver's tolerances.
    - `options`: passed to `optimistix.least_squares` (e.g. ``{"jac": "bwd"}``).
    - `max_pairs`: passed to `soft_silhouette`.
    - `calibrate`: silhouette stages compare with soft targets made through the model's own edge
      profile (`calibrated_targets`); False compares with the area-averaged masks.
    - `throw`: raise if an optimistix stage fails.

    **Returns:** a `PoseFit` (fields batched like the observations).

    **Raises:** `ValueError` for a wrong option, an `init` of the wrong shape, unknown DOF names,
    a bad schedule, estimating the root or shape without keypoints, or a batch with silhouettes.
    """
    obs = observations
    plan = prepare_plan(
        hand, obs, parametrisation=parametrisation, root=root, shape=shape, input_dofs=input_dofs, prior=prior,
        temperature=temperature, loss=loss, robust_scale=robust_scale, size_sigma=size_sigma, bone_sigma=bone_sigma,
        noise_rounds=noise_rounds, solver=solver, schedule=schedule, max_steps=max_steps, calibrate=calibrate, prior_dof=prior_dof,
    )
    for name, v in (("rtol", rtol), ("atol", atol)):
        if not is_real_number(v) or not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")
    dtype = jnp.result_type(hand.skeleton.offsets.dtype, float)
    if plan.needs_stages and dtype != jax.dtypes.canonicalize_dtype(np.float64):
        # optimistix's Levenberg-Marquardt damps in JAX's widest float, which its linear solve
        # then refuses beside float32 variables
        raise ValueError(
            f"hand: a {np.dtype(dtype).name} hand with jax_enable_x64 on cannot run the silhouette stages; use a float64 hand "
            "(default_hand(dtype=jnp.float64)) or leave x64 off (keypoint fits run in float32 either way)"
        )
    start = initial_start(hand, obs, plan, init, dtype)
    out = _Outcome(plan.batch)
    kp = data = spread = None
    if plan.keypoints:
        kp, data = fit_keypoints(hand, obs, plan, *keypoint_start(plan, start, dtype), dtype)
        if plan.root == "estimate" and obs.silhouettes is None:  # the report checks the root's spread (stages refit the root)
            spread = keypoint_solver.posterior_spread(kp.posterior_h, np.asarray(data.known_mask, bool), root=plan.root, shape=plan.shape)
        out.keypoints(plan, kp, data, *keypoint_report(obs, plan, kp, data, None if spread is None else spread[1]))
    scale, bone_scales, skeleton = _shape_outputs(hand, plan, kp, plan.batch)
    if plan.needs_stages:
        _run_stages(out, hand, obs, plan, start, kp, data, skeleton, scale, dtype, init is not None, solver=solver, rtol=rtol, atol=atol,
                    options=options, max_pairs=max_pairs, calibrate=calibrate, throw=throw)
    batch = plan.batch
    # the outputs are concrete here: shape them on the host (each eager jnp op on a new shape
    # would compile a program of its own in a user's first call)
    shaped = lambda x: None if x is None else on_device(np.asarray(x).reshape(batch))
    flat = lambda x: None if x is None else on_device(np.asarray(x).reshape(tuple(batch) + x.shape[1:]))
    noise_px = noise_mm = None
    if kp is not None and kp.robust2 is not None:
        noise_px = shaped(np.asarray(kp.noise2) * _seen_mean(data.noise2, data.conf2))
    if kp is not None and kp.robust3 is not None:
        noise_mm = shaped(np.asarray(kp.noise3) * _seen_mean(data.noise3, data.conf3) / MM)
    posterior = None
    if kp is not None and data is not None and not plan.needs_stages:  # stages move the answer off the keypoint fit
        posterior = Posterior(hessian=np.asarray(kp.posterior_h), known=np.asarray(data.known_mask, bool),
                              scale=np.exp(np.asarray(kp.log_scale, np.float64)), widen=_spread_factors(obs), batch=tuple(batch),
                              root=plan.root, shape=plan.shape, unwidened=spread)
    root_out = out.root if out.root is not None else (on_device(np.eye(4), dtype) if obs.root is None else obs.root.astype(dtype))
    return PoseFit(
        theta=out.theta,
        root=root_out,
        scale=scale,
        bone_scales=bone_scales,
        skeleton=skeleton,
        tau_hat=out.tau,
        losses=out.losses,
        loss=on_device(sum(np.asarray(v) for v in out.losses.values())) if out.losses else on_device(np.zeros(batch), dtype),
        noise_px=noise_px,
        noise_mm=noise_mm,
        keypoint_weights_2d=None if kp is None else flat(kp.robust2),
        keypoint_weights_3d=None if kp is None else flat(kp.robust3),
        n_steps=shaped(out.n_steps),
        result=out.result,
        converged=shaped(out.converged),
        iou=out.iou,
        edge_offset=out.edge_offset,
        keypoint_rms_px=shaped(out.rms_px),
        keypoint_rms_mm=shaped(out.rms_mm),
        frame_consistent=shaped(out.frame_ok),
        posterior=posterior,
        stage_steps=out.stage_steps,
        consistent=not out.issues,
        issues=tuple(out.issues + out.solver_issues),
    )


def _seen_mean(levels, conf) -> np.ndarray:
    """(B,) the mean noise level of each frame's landmarks seen (of all of them where none is):
    an unseen landmark's level is a placeholder (in a view that does not see the hand, the
    calibrated level's floor of 1e-3 px, which halved the level reported of two views)."""
    levels, seen = np.asarray(levels), np.asarray(conf) > 0
    axes = tuple(range(1, levels.ndim))
    n = seen.sum(axis=axes)
    return np.where(n > 0, np.sum(np.where(seen, levels, 0.0), axis=axes) / np.maximum(n, 1), np.mean(levels, axis=axes))


def _spread_factors(obs: Observations) -> np.ndarray:
    """(root, angles, size) factors widening the reported spread: the keypoint conventions'
    calibrated `KeypointConvention.spread` (the larger of two), else 1."""
    out = np.ones(3)
    for k in (obs.keypoints_2d, obs.keypoints_3d):
        if k is not None and k.convention.spread is not None:
            out = np.maximum(out, k.convention.spread)
    return out


class _Outcome:
    """What the steps find, gathered for the `PoseFit` (host side)."""

    def __init__(self, batch):
        n = int(np.prod(batch)) if batch else 1
        self.batch = batch
        self.frame_ok = np.ones(n, bool)
        self.supported = np.ones(n, bool)
        self.issues: list[str] = []
        self.solver_issues: list[str] = []
        self.theta = self.root = self.tau = self.iou = self.rms_px = self.rms_mm = self.edge_offset = None
        self.losses: dict = {}
        self.n_steps = np.zeros(n, int)
        self.converged = np.ones(n, bool)
        self.stage_steps: tuple[int, ...] = ()
        self.result = optx.RESULTS.successful

    def keypoints(self, plan, kp: KeypointSolution, data, frame_ok, supported, msgs, rms_px, rms_mm):
        batch = self.batch
        self.frame_ok &= frame_ok
        self.supported &= supported
        self.issues += _group(msgs, bool(batch))
        self.rms_px, self.rms_mm = rms_px, rms_mm
        host = lambda x, shape: on_device(np.asarray(x).reshape(shape))
        self.theta = host(kp.theta, tuple(batch) + (N_DOF,))
        self.root = host(kp.root, tuple(batch) + (4, 4))
        solved = np.asarray(kp.converged)
        self.converged = solved & self.supported
        self.n_steps = np.asarray(kp.steps).astype(int)
        self.losses = {"keypoints": host(kp.data_cost, batch), "prior": host(kp.prior_cost, batch)}
        stuck = ~solved & self.supported  # (frames without data are reported as such)
        if stuck.any():
            steps = plan.max_steps or KEYPOINT_MAX_STEPS
            msg = f"keypoint solver: max_steps ({steps} per round) reached before converging"
            self.solver_issues += _group({msg: [int(i) for i in np.flatnonzero(stuck)]}, bool(batch))
            self.result = optx.RESULTS.max_steps_reached


def _run_stages(out: _Outcome, hand, obs, plan: PosePlan, start, kp, data, skeleton, scale, dtype, init_given, **solve):
    """The optimistix stages (one posture), after the keypoint fit when there are keypoints."""
    stage_hand, stage_obs = hand, obs
    angles0 = start
    if kp is not None:
        stage_hand = _reshaped_hand(hand, skeleton) if plan.shape != "known" else hand
        stage_obs = held_keypoints(obs, kp, data, scale)
        if plan.parametrisation == "angles":
            angles0 = kp.theta[0]
    if kp is not None and plan.parametrisation == "inputs" and init_given is False:
        # the inputs whose natural posture (without limits) is the keypoint fit's posture
        dyn = hand.dynamics
        angles0 = jnp.where(obs.known_mask, 0.0, dyn.hessian() @ kp.theta[0] - dyn.rhs(jnp.zeros(N_DOF, dtype)))
    y = stage_start(stage_hand, plan, angles0, dtype, obs)
    setup = stage_setup(plan)
    if obs.silhouettes is not None:
        issues, seen = silhouette_precheck(stage_hand, stage_obs, final_theta(y, stage_hand, stage_obs, setup))
        weighted = float(obs.silhouettes.weight) > 0  # (weight 0: the masks do not enter the fit)
        keypoints = [k for k in (obs.keypoints_2d, obs.keypoints_3d) if k is not None and float(k.weight) > 0]
        if not (seen and weighted) and not keypoints and (plan.free or setup.edge_views):
            out.supported[:] = False  # no view has a mask to fit: the answer is the prior's
            if not weighted:
                issues.append("silhouettes: weight 0; the masks do not enter the fit, whose answer is the prior's")
        out.issues += issues
    if plan.free or setup.free_root or setup.edge_views:
        y, result, steps, out.stage_steps, ok, s_issues, out.losses, pairs = solve_stages(
            stage_hand, stage_obs, plan, y, dtype=dtype, **solve
        )
        out.solver_issues += s_issues
        out.result = result
    else:
        steps, ok, pairs = 0, True, None
        terms = residual_terms(y, stage_hand, stage_obs, setup, jnp.asarray(plan.prior, dtype))
        out.losses = {k: 0.5 * jnp.sum(v**2) for k, v in terms.items()}
    out.theta = final_theta(y, stage_hand, stage_obs, setup)
    if plan.parametrisation == "inputs":
        tau = np.zeros(N_DOF, dtype)  # on the host: the eager scatter compiled a program
        tau[list(plan.free)] = np.asarray(y)[: len(plan.free)]
        out.tau = on_device(tau)
    out.n_steps = out.n_steps + steps
    out.converged = out.converged & ok & out.supported
    out.root = stage_root(y, stage_obs, plan)
    if plan.edge_views:
        out.edge_offset = on_device(np.asarray(edge_offsets_from_free(y, setup)))
    elif obs.silhouettes is not None and np.any(np.asarray(obs.silhouettes.edge_offset) != 0):
        out.edge_offset = obs.silhouettes.edge_offset  # given
    if out.root is not None:
        stage_obs = eqx.tree_at(lambda o: o.root, stage_obs, out.root)
    if obs.silhouettes is not None:
        out.iou, sil_issues = silhouette_report(stage_hand, out.theta, stage_obs, out.issues, plan, pairs, out.edge_offset)
        out.issues += sil_issues
    if plan.keypoints:
        rms_px, rms_mm, msgs = stage_keypoint_check(stage_hand, out.theta, stage_obs)
        out.rms_px = rms_px if rms_px is not None else out.rms_px
        out.rms_mm = rms_mm if rms_mm is not None else out.rms_mm
        out.issues += [m for m in msgs if m not in out.issues]
    if out.issues:
        out.frame_ok[:] = False


def _group(messages: dict[str, list[int]], batched: bool) -> list[str]:
    out = []
    for msg, frames in messages.items():
        if not batched:
            out.append(msg)
        else:
            shown = ", ".join(str(i) for i in frames[:8]) + (", ..." if len(frames) > 8 else "")
            out.append(f"{msg} (frame{'s' if len(frames) > 1 else ''} {shown}; {len(frames)} in all)")
    return out


def _shape_outputs(hand: Hand, plan: PosePlan, kp: KeypointSolution | None, batch):
    """(scale (*batch,), bone_scales (*batch, 24) or None, skeleton): the frames' skeletons,
    `Skeleton.with_bone_scales` of their factors (on the host: the fit's outputs are concrete)."""
    dtype = hand.skeleton.offsets.dtype
    if kp is None or plan.shape == "known":
        return on_device(np.ones(batch, dtype)), None, hand.skeleton
    s = np.exp(np.asarray(kp.log_scale)).astype(dtype)
    factors = s[:, None] * (np.exp(np.asarray(kp.log_bones)).astype(dtype) if plan.shape == "bones" else np.ones((s.shape[0], N_BONES), dtype))
    factors = factors.reshape(tuple(batch) + (N_BONES,))
    bones = on_device(factors) if plan.shape == "bones" else None
    return on_device(s.reshape(batch)), bones, hand.skeleton.with_bone_scales(factors)
