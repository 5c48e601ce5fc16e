"""`fit_pose`'s optimistix stages: silhouettes coarse to fine, direct inputs, or a solver of the
caller's, over one posture (after the keypoint fit when there are keypoints), and the report of
how the answer matches the masks and landmarks.

Every stage runs on one canvas with padded meshes and traced data, so all stages share one
compiled program (`jaxhand.fitting.silhouette_solver`); the programs around it (the posture,
the root, the fraction of the hand a camera sees, the IoU) are stored programs too.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxhand.camera import Camera, project
from jaxhand.compilation_cache import cacheable_jit, committed, on_device
from jaxhand.hand import Hand

from .bounded_angles import joint_bounds, unbounded_angles
from .keypoint_solver import KeypointData, KeypointSolution
from .observations import Observations
from .pose_keypoints import KEYPOINT_3D_THRESHOLD
from .pose_plan import PosePlan
from .pose_residuals import (
    MM,
    N_ROOT_VARIABLES,
    SILHOUETTE_NOISE,
    PoseSetup,
    pose_residuals,
    residual_terms,
    root_from_free,
    theta_from_free,
)
from .silhouette_solver import (
    FINAL_STAGE_FTOL,
    STAGE_FTOL,
    SilhouetteStage,
    StageLevenbergMarquardt,
    stage_cameras,
    stage_hand,
    stage_max_pairs,
)
from .silhouette_targets import REFERENCE_SIZE, edge_targets, model_silhouettes, pool_masks, signed_distance, silhouette_iou
from .solvers import default_solver

KEYPOINT_START_FTOL = 1e-4
"""That stage ends at an accepted step that gains less than this fraction of the loss
(`StageLevenbergMarquardt`'s ``final_ftol``; a silhouette-only fit's last stage runs on, 0). On
the same 24 frames, 19 fits then converge against 2 with 0 (the others run to ``max_steps``
still gaining a little), the root error unchanged (6.99 deg)."""

KEYPOINT_SILHOUETTE_GAIN = 16.0
"""With keypoints too, the silhouettes weigh this many times their posterior share
(``weight / SILHOUETTE_NOISE²``). The posterior counts a detector's 21 landmark errors as
independent; they are not (MediaPipe's err together: one tilt, one offset for the whole hand),
so it trusts them more than they deserve against the hand's outline. Chosen on the calibration
split of ``benchmarks/observation_pairs.py`` (MediaPipe's landmarks, 24 frames) with the masks
of a segmentation model (MediaPipe's selfie segmentation, 128 px): root rotation 7.13 deg off
at gain 1, 5.79 at 4, 4.89 at 16, 5.00 at 32, angles 6.85, 6.55, 6.57, 7.20 deg (at 64 px:
8.13 deg at 1, 6.39 at 16). A mask whose edge is off everywhere (dilated 2 px, IoU 0.89) loses
a little: 10.66 against 10.10 deg; lower `SilhouetteObs.weight` for masks that poor.

Where the user gives the landmarks' noise level (`Keypoints2DObs(noise=)`), the posterior stands
as stated (gain 1). Exact landmarks given at 0.5 px with an exact 128 px mask (the README's
example) then fit to 0.30 deg; at gain 16 the mask's own resolution would limit them to 1.10."""

STAGE_MAX_STEPS = 64
"""Levenberg-Marquardt steps per silhouette stage (default)."""

KEYPOINT_STAGE_MAX_STEPS = 128
"""The same for the one stage that follows a keypoint fit: its silhouettes weigh more
(`KEYPOINT_SILHOUETTE_GAIN`), the problem is stiffer and Levenberg-Marquardt slower. On the
calibration frames above, 64 steps leave 8 of 24 fits short of `KEYPOINT_START_FTOL` (root
4.89 deg), 128 steps 1 of 24 (root 4.47 deg, angles 6.51; 3.2 s a frame against 1.9)."""

STAGE_COMPILER_OPTIONS = {"xla_backend_optimization_level": 1}
"""XLA options of the optimistix stages (silhouettes, direct inputs) on the CPU: LLVM's
optimisation at level 1 instead of 2. Measured on a silhouette stage (keypoints and a 128 px
mask, a program of some 630 kernels): it compiles in 23.8-25.2 s instead of 27.6-30.5 s on a
2-core machine and runs as fast or faster (17 steps in 0.78-0.89 s against 0.94-1.07 s; the
same answer), each pair compiled in one process. The older loop emitter, which the keypoint
solver uses (`pose_keypoints.BATCH_COMPILER_OPTIONS`), compiles it barely faster (24.0 s) and runs it slower
(1.58 s)."""


# ------------------------------------------------------------------------------------------
# The stage program and its data


@cacheable_jit(cpu_compiler_options=STAGE_COMPILER_OPTIONS)  # no host callback: the persistent compilation cache keeps it
def _solve_stage(y0, hand, obs, setup, prior, targets, solver, max_steps, options, throw):
    args = (hand, obs, setup, prior, targets)
    sol = optx.least_squares(pose_residuals, solver, y0, args=args, options=options, max_steps=max_steps, throw=throw)
    names: list[str] = []

    def term_list(y):  # the terms in `pose_residuals`' order (a dict output would come back sorted)
        terms = residual_terms(y, hand, obs, setup, prior, targets)
        names.extend(terms)
        return list(terms.values())

    sizes = [t.size for t in jax.eval_shape(term_list, y0)]
    residual = getattr(getattr(sol.state, "f_info", None), "residual", None)  # Gauss-Newton solvers: r(sol.value)
    if names and isinstance(residual, jax.Array) and residual.shape == (sum(sizes),):
        # the solver's own residual at its answer: no second (primal) silhouette kernel in the program
        terms = dict(zip(names, jnp.split(residual, np.cumsum(sizes)[:-1])))
    else:
        terms = residual_terms(sol.value, hand, obs, setup, prior, targets)
    losses = {k: 0.5 * jnp.sum(v**2) for k, v in terms.items()}
    # compared in the program: an eager comparison on the host would lower a program of its own
    solved = sol.result == optx.RESULTS.successful
    return sol.value, sol.result, solved, sol.stats["num_steps"], losses


def _stage_data(hand, theta, root, obs, size, sigma, max_pairs, cams_s, calibrate, dtype, edges=False) -> SilhouetteStage:
    """A stage's `SilhouetteStage` on the masks' canvas (`cams_s`: `stage_cameras`), its targets
    calibrated at the stage's start (`theta`, `root`); with `edges`, what moves them with each
    view's edge offset too (`EdgeTargets`)."""
    sil = obs.silhouettes
    big_h, big_w = sil.cameras.height, sil.cameras.width
    parts = None
    if calibrate:
        v = hand.posed_vertices(*committed(theta, root))
        parts = edge_targets(v, hand.faces, cams_s, sil.masks, size, sigma, max_pairs, on_canvas=True)
        # fitted offsets move the targets from their own d = 0; a known one moves them here
        known = np.asarray(sil.edge_offset, np.float64)
        small = parts.targets(known * (size[0] / big_h)) if known.any() and not edges else parts.base
    else:
        small = pool_masks(sil.masks, size)
    host = lambda x: on_device(np.asarray(x), dtype)

    def canvas(x):  # (C, h, w) in the top-left corner of (C, H, W) zeros
        out = np.zeros(x.shape[:-2] + (big_h, big_w))
        out[..., : size[0], : size[1]] = np.asarray(x)
        return host(out)

    # the pixels each view's residual counts: the stage's corner, weighed by the share of the
    # mask's pixels there that speak for the hand (`SilhouetteObs.valid`)
    active = np.zeros((sil.masks.shape[0], big_h, big_w))
    active[:, : size[0], : size[1]] = 1.0 if sil.valid is None else pool_masks(np.asarray(sil.valid, np.float64), size)
    extra = {}
    if edges and parts is not None:
        extra = dict(distance=canvas(parts.distance), edge=host(parts.edge), ratio=host(size[0] / big_h))
    scale = REFERENCE_SIZE / math.sqrt(size[0] * size[1])
    return SilhouetteStage(canvas(small), host(active), host(cams_s.intrinsics), host(sigma), host(scale), **extra)


def _all_stages_pairs(hand, obs, plan, theta, root) -> int:
    """The largest pair capacity that the stages need at `theta`, `root`: one capacity (one
    program) for every stage unless the fit moves the hand into needing more."""
    cams = obs.silhouettes.cameras
    canvas = (cams.height, cams.width)
    out = 0
    for size, sigma in plan.stages:
        hand_s = stage_hand(hand, cams, size, root, pad=True)
        out = max(out, stage_max_pairs(hand_s.posed_vertices(*committed(theta, root)), hand_s.faces, stage_cameras(cams, size), canvas, sigma))
    return out


# ------------------------------------------------------------------------------------------
# The posture, the root and the view at the stages' variables


def final_theta(y, hand, obs, setup):
    # the posture depends on the parametrisation and the free DOF only: one program for every
    # stage (not one per image size, sigma and pair capacity)
    return _theta_jit(y, hand, obs, PoseSetup(setup.parametrisation, setup.free, None, 0.0, None))


@cacheable_jit
def _theta_jit(y, hand, obs, setup):
    return theta_from_free(y, hand, obs, setup)


def stage_root(y, obs, plan: PosePlan):
    """The root at the stages' free variables `y` (``obs.root`` unless the stages fit it)."""
    if plan.root != "estimate":
        return obs.root
    return _root_jit(y, obs, PoseSetup(plan.parametrisation, plan.free, None, 0.0, None, free_root=True))


@cacheable_jit
def _root_jit(y, obs, setup):
    return root_from_free(y, obs, setup)


def _visible_fraction(hand: Hand, theta, root, cams: Camera):
    """Per view: the fraction of posed vertices that project inside the image, in front."""
    return np.asarray(_inside_fraction(hand.posed_vertices(*committed(theta, root)), cams))


@cacheable_jit
def _inside_fraction(v, cams: Camera):
    # one program (eagerly, each of these ops would compile its own in a first call)
    def one(c):
        uv, z = project(c, v)
        inside = (z > c.near) & (z < c.far) & (uv[:, 0] >= 0) & (uv[:, 0] < c.width) & (uv[:, 1] >= 0) & (uv[:, 1] < c.height)
        return jnp.mean(inside.astype(v.dtype))

    return jax.vmap(one)(cams)


# ------------------------------------------------------------------------------------------
# The stages


def held_keypoints(obs: Observations, kp: KeypointSolution, data: KeypointData, scale) -> Observations:
    """The observations with the keypoint fit's root as the stages' start, its noise levels
    filled in and its robust weights folded into the confidences (the stages then weigh
    landmarks as it did), and the silhouettes in units of their noise too (`SILHOUETTE_NOISE`;
    times `KEYPOINT_SILHOUETTE_GAIN` unless the landmarks' noise level was given): with the
    prior at ``1 / T``, every term is then the posterior's."""
    k2, k3, sil = obs.keypoints_2d, obs.keypoints_3d, obs.silhouettes
    if sil is not None:
        given = any(k is not None and k.noise is not None for k in (k2, k3))  # the user's noise level stands as given
        gain = 1.0 if given else KEYPOINT_SILHOUETTE_GAIN
        sil = eqx.tree_at(lambda s: s.weight, sil, sil.weight * gain / SILHOUETTE_NOISE**2)
    if k2 is not None:
        noise = data.noise2[0] * kp.noise2[0]
        conf = k2.confidence * kp.robust2[0]
        conv = k2.convention.replace(offsets=k2.convention.offsets * scale)
        k2 = eqx.tree_at(lambda o: (o.noise, o.confidence, o.convention), k2, (noise, conf, conv), is_leaf=lambda x: x is None)
    if k3 is not None:
        noise = data.noise3[0] * kp.noise3[0]
        conf = k3.confidence * kp.robust3[0]
        conv = k3.convention.replace(offsets=k3.convention.offsets * scale)
        k3 = eqx.tree_at(lambda o: (o.noise, o.confidence, o.convention), k3, (noise, conf, conv), is_leaf=lambda x: x is None)
    return Observations(
        known_mask=obs.known_mask, known_values=obs.known_values, silhouettes=sil,
        keypoints_2d=k2, keypoints_3d=k3, root=kp.root[0],
    )


def _stage_obs(obs: Observations, targets) -> Observations:
    """The observations a stage's program takes: without `SilhouetteObs.valid`, whose pixels its
    targets' weights carry already (`_stage_data`), so that a fit with a valid region and one
    without share one compiled stage (the pytree's structure is part of the program)."""
    if isinstance(targets, SilhouetteStage) and obs.silhouettes is not None and obs.silhouettes.valid is not None:
        return eqx.tree_at(lambda o: o.silhouettes.valid, obs, None)
    return obs


def stage_setup(plan: PosePlan) -> PoseSetup:
    size, sigma = plan.stages[-1] if plan.stages else (None, 1.0)
    return PoseSetup(plan.parametrisation, plan.free, size, sigma, None, free_root=plan.root == "estimate", edge_views=plan.edge_views)


def stage_start(hand, plan: PosePlan, start, dtype, obs: Observations):
    """The stages' free variables at `start` (angles (25,) [rad] or inputs (25,) [N·m]; then
    the root's `N_ROOT_VARIABLES`, zero: the keypoint fit's root; then the views' edge offsets
    at their prior's mean), committed to the device as every later stage's start is (an
    uncommitted first start would compile the programs it meets twice, once per placement)."""
    idx = np.asarray(plan.free, int)
    root = np.zeros(N_ROOT_VARIABLES if plan.root == "estimate" else 0)
    if plan.edge_views:
        root = np.concatenate([root, np.asarray(obs.silhouettes.edge_offset, np.float64)])
    if not plan.free:
        return committed(on_device(root, dtype))[0]
    if plan.parametrisation == "angles":
        lower, upper = joint_bounds(hand, dtype)
        posture = np.asarray(unbounded_angles(np.asarray(start, np.float64), np.asarray(lower, np.float64), np.asarray(upper, np.float64)))[idx]
    else:
        posture = np.asarray(start, np.float64)[idx]
    return committed(on_device(np.concatenate([posture, root]), dtype))[0]  # from the host: no eager op compiles


def solve_stages(hand, obs, plan: PosePlan, y, *, solver, rtol, atol, options, max_pairs, calibrate, throw, dtype):
    """The optimistix stages from free variables `y`. Returns (y, result, steps, stage_steps,
    converged, solver issues, losses)."""
    if solver is None and obs.silhouettes is None:
        solver = default_solver(rtol, atol)
    elif solver is None:  # silhouette stages stop when they settle (`StageLevenbergMarquardt`)
        solver = StageLevenbergMarquardt(rtol, atol, STAGE_FTOL, KEYPOINT_START_FTOL if plan.keypoints else FINAL_STAGE_FTOL)
    options = {} if options is None else dict(options)
    max_steps = plan.max_steps or (KEYPOINT_STAGE_MAX_STEPS if plan.keypoints else STAGE_MAX_STEPS)
    total, stage_steps, converged, issues = 0, [], True, []
    result, losses = optx.RESULTS.successful, {}
    prior = on_device(plan.prior, dtype)
    pairs = max_pairs
    # every later stage starts from the previous one's output, an array committed to its
    # device; the first start is committed alike (`stage_start`), or JAX would compile the
    # stage solver twice (once per argument placement) and the stages no longer share one program
    y = committed(jnp.asarray(y))[0]
    n_stages = len(plan.stages)
    free_root = plan.root == "estimate"
    for k, (size, sigma) in enumerate(plan.stages):
        stage_solver_k = solver.final_stage() if isinstance(solver, StageLevenbergMarquardt) and k == n_stages - 1 else solver
        setup = PoseSetup(plan.parametrisation, plan.free, size, sigma, max_pairs, free_root=free_root, edge_views=plan.edge_views)
        targets, hand_s = None, hand
        if obs.silhouettes is not None:
            # every stage on one canvas, with padded meshes and traced data: one program for all
            # stages (silhouette_solver), the stage's own mesh, and the one-pass Jacobian
            cams = obs.silhouettes.cameras
            canvas, cams_s = (cams.height, cams.width), stage_cameras(cams, size)
            theta_now, root_now = final_theta(y, hand, obs, setup), stage_root(y, obs, plan)
            hand_s = stage_hand(hand, cams, size, root_now, pad=True)
            if max_pairs is None:  # the largest capacity so far: later stages mostly reuse the program
                need = stage_max_pairs(hand_s.posed_vertices(*committed(theta_now, root_now)), hand_s.faces, cams_s, canvas, sigma)
                pairs = max(pairs or _all_stages_pairs(hand, obs, plan, theta_now, root_now), need)
            one_pass = options.get("jac", "fwd") == "fwd"
            setup = PoseSetup(
                plan.parametrisation, plan.free, canvas, plan.stages[-1][1], pairs, one_pass, free_root=free_root, edge_views=plan.edge_views
            )
            targets = _stage_data(hand_s, theta_now, root_now, obs, size, sigma, pairs, cams_s, calibrate, dtype, edges=bool(plan.edge_views))
        stage_obs = _stage_obs(obs, targets)
        y, result, solved, steps, losses = _solve_stage(
            y, hand_s, stage_obs, setup, prior, targets, stage_solver_k, int(max_steps), options, throw
        )
        stage_steps.append(int(steps))
        total += int(steps)
        ok = bool(solved)
        converged &= ok
        if not ok:
            # RESULTS[item] is equinox's message lookup; pyright reads it as type arguments
            message = optx.RESULTS[result]  # pyright: ignore[reportInvalidTypeArguments]
            issues.append(f"solver stage {size} px, sigma {sigma}: {message} after {int(steps)} steps")
    return y, result, total, tuple(stage_steps), converged, issues, losses, pairs


# ------------------------------------------------------------------------------------------
# What the answer says about the observations


IOU_THRESHOLD = 0.85  # a view whose fitted silhouette overlaps its mask less is reported


def _iou(hand, theta, obs, sigma, pairs, offset=None):
    """IoU of the hard (sigma = HARD_SIGMA) silhouette with each target mask (its edge moved in
    by the fitted `offset` (C,) [px], if any: the outline the fit read), through the program
    of the stages' calibrated targets (the last stage's `sigma` and pair capacity `pairs`):
    nothing more to compile."""
    sil = obs.silhouettes
    size = (sil.cameras.height, sil.cameras.width)
    v = hand.posed_vertices(*committed(theta, obs.root))
    target = np.asarray(sil.masks) >= 0.5
    if offset is not None:
        target = np.stack([signed_distance(m) + d < 0 for m, d in zip(target, np.asarray(offset))])
    valid = np.ones(target.shape, bool) if sil.valid is None else np.asarray(sil.valid) >= 0.5
    if pairs is None:
        return silhouette_iou(v, hand.faces, sil.cameras, on_device(target.astype(np.float64), v.dtype), on_device(valid, bool), size)
    cams = stage_cameras(sil.cameras, size)
    pairs = max(pairs, stage_max_pairs(v, hand.faces, cams, size, sigma))  # the last stage's mesh may be coarser
    _, pred = model_silhouettes(v, hand.faces, cams, size, sigma, pairs, on_canvas=True)
    inter, union = np.sum(pred & target & valid, axis=(-2, -1)), np.sum((pred | target) & valid, axis=(-2, -1))
    return on_device(np.where(union > 0, inter / np.maximum(union, 1), np.nan), v.dtype)


def silhouette_report(hand, theta, obs, issues_pre, plan, pairs, offset=None):
    iou = _iou(hand, theta, obs, plan.stages[-1][1], pairs, offset)
    out = []
    for k, value in enumerate(np.asarray(iou)):
        if np.isfinite(value) and value < IOU_THRESHOLD and not any(m.startswith(f"silhouette view {k}:") for m in issues_pre):
            out.append(
                f"silhouette view {k}: IoU {value:.3f} of the fitted posture with the target (< {IOU_THRESHOLD}); "
                "the observations contradict each other or the known angles"
            )
    return iou, out


def silhouette_precheck(hand, obs, theta0):
    """The silhouettes' issues before the fit (a camera that does not see the hand, or sees
    little of it; an empty mask), and whether any view can support an answer: its camera sees
    the hand and its mask is not empty (where valid)."""
    sil = obs.silhouettes
    frac = _visible_fraction(hand, theta0, obs.root, sil.cameras)
    area = np.sum(np.asarray(sil.masks) * (1.0 if sil.valid is None else np.asarray(sil.valid)), axis=(-2, -1))
    issues = []
    for k in range(len(frac)):
        if frac[k] == 0:
            issues.append(f"silhouette view {k}: the camera does not see the hand (no vertex projects into its image)")
        elif frac[k] < 0.5:
            issues.append(f"silhouette view {k}: the camera sees only {100 * frac[k]:.0f}% of the hand's vertices")
        if area[k] == 0:
            issues.append(f"silhouette view {k}: the target mask is empty" + ("" if sil.valid is None else " where it is valid"))
    return issues, bool(np.any((frac > 0) & (area > 0)))


def stage_keypoint_check(hand, theta, obs):
    """RMS keypoint errors [px], [mm] of the stages' posture over visible landmarks, and the
    3-D contradiction message (the keypoint fit's own checks ran before)."""
    kin = hand.kinematics(theta, obs.root)
    rms_px = rms_mm = None
    msgs = []
    if obs.keypoints_2d is not None:
        k2 = obs.keypoints_2d
        lm = k2.convention.landmarks(kin, hand.skeleton)
        uv = jax.vmap(lambda c: project(c, lm)[0])(k2.cameras)
        err2 = jnp.sum(jnp.where(k2.visible[..., None], uv - k2.pixels, 0.0) ** 2, axis=-1)
        rms_px = np.asarray(jnp.sqrt(jnp.sum(err2) / jnp.maximum(jnp.sum(k2.visible), 1)))[None]
    if obs.keypoints_3d is not None:
        k3 = obs.keypoints_3d
        lm = k3.convention.landmarks(kin, hand.skeleton)
        err3 = jnp.sum(jnp.where(k3.visible[:, None], lm - k3.points, 0.0) ** 2, axis=-1)
        rms_mm = np.asarray(jnp.sqrt(jnp.sum(err3) / jnp.maximum(jnp.sum(k3.visible), 1)) / MM)[None]
        if float(rms_mm[0]) > KEYPOINT_3D_THRESHOLD:
            msgs.append(f"keypoints_3d: RMS error {float(rms_mm[0]):.2f} mm at the optimum (> {KEYPOINT_3D_THRESHOLD} mm)")
    return rms_px, rms_mm, msgs
