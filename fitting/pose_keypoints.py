"""`fit_pose`'s keypoint fit: every frame's root, shape, angles, noise levels and robust weights
in one compiled program (`jaxhand.fitting.keypoint_solver`), and the report of what its answer
says about the observations.

The observations are shaped on the host at a bucketed batch size (`batch_bucket`), so videos of
nearby lengths share one program, and the solver is a stored program
(`jaxhand.program_store`): a later process loads it untraced. On the CPU it compiles with
`BATCH_COMPILER_OPTIONS`, or `SMALL_BATCH_COMPILER_OPTIONS` for a few frames.
"""

from __future__ import annotations

import equinox as eqx
import jax
import numpy as np

from jaxhand.compilation_cache import cacheable_jit, on_device
from jaxhand.hand import Hand
from jaxhand.skeleton import N_DOF

from . import keypoint_solver
from .keypoint_conventions import landmark_spread
from .keypoint_solver import KeypointData, KeypointFitConfig, KeypointFitParams, KeypointSolution, model_arrays, solve_keypoints
from .observations import Observations
from .pose_plan import PosePlan
from .pose_residuals import MM
from .robust import loss_index

KEYPOINT_MAX_STEPS = 30
"""Levenberg-Marquardt steps per noise-estimation round of the keypoint fit (default)."""


# ------------------------------------------------------------------------------------------
# The solver programs


BATCH_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_use_fusion_emitters": False}
"""XLA options of keypoint fits of more than `SMALL_BATCH` frames on the CPU.

- No YNNPACK fusions: by default XLA's CPU backend hands reductions to YNNPACK, whose kernels
  are slow on the solver's small per-frame reductions over a minor frame axis (3x3 weights, 32
  parameters): without them a 1,024-frame fit runs about 1.3x as fast in float32 (float64
  programs run alike either way).
- XLA's older loop emitter instead of its MLIR fusion emitters: the solver's program is some
  370 small kernels, and the emitters' MLIR pipeline is a quarter of their compile. Without
  them a fresh process compiles the batched solver in 7.7 s instead of 12.2 s (float64, 256
  frames, on a 2-core machine), and it runs as fast (float32, 1,024 frames: 1,801 against
  1,568 frames/s, timed alternately in one process).

``benchmarks/time_to_result.py`` times the batched fit against XLA's defaults (the ``batched``
rows), ``benchmarks/real_observations.py`` the first call's compile. Skinning and the natural
posture keep XLA's defaults, which are faster there (the natural posture of 256 inputs: 5.8 ms
against 8.5 ms with the older emitter)."""

SMALL_BATCH_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0, "xla_cpu_use_fusion_emitters": False}
"""XLA options of keypoint fits of at most `SMALL_BATCH` frames on the CPU: backend optimisation
off and the older loop emitter (see `BATCH_COMPILER_OPTIONS`). A single frame's first call then
compiles in 2.1-2.5 s instead of 5.3 s with optimisation off alone (its run, about 4 ms, barely
changes; fully optimised it compiles in 3.8 s and runs in 2 ms: the wait that counts here is the
compile). Other backends compile with optimisation off alone."""


def _solve_keypoints_impl(hand, data, cfg, prm):
    return solve_keypoints(hand, data, cfg, prm)


# stored (`jaxhand.program_store`): a later process loads the traced program instead of tracing
# the solver (a second or two); on the CPU it compiles with `BATCH_COMPILER_OPTIONS`
_solve_keypoints_jit = cacheable_jit(_solve_keypoints_impl, finite=lambda out: out.theta, cpu_compiler_options=BATCH_COMPILER_OPTIONS)


_solve_keypoints_other = eqx.filter_jit(_solve_keypoints_impl)  # backends other than CPU: XLA's defaults


SMALL_BATCH = 16
"""Keypoint fits of at most this many frames compile with XLA's backend optimisation off
(`SMALL_BATCH_COMPILER_OPTIONS`): that halves the compile of their first call (seconds), and
their run, a millisecond or two, barely changes (larger batches compile optimised: there the
run time is what counts)."""


def _solve_keypoints_small_impl(hand, data, cfg, prm):
    return solve_keypoints(hand, data, cfg, prm)


_solve_keypoints_small = cacheable_jit(
    _solve_keypoints_small_impl, finite=lambda out: out.theta, cpu_compiler_options=SMALL_BATCH_COMPILER_OPTIONS
)


_solve_keypoints_small_other = eqx.filter_jit(  # pyright: ignore[reportCallIssue]
    _solve_keypoints_small_impl, compiler_options={"xla_backend_optimization_level": 0}
)  # backends other than CPU


# ------------------------------------------------------------------------------------------
# The data, and the fit


def batch_bucket(n: int) -> int:
    """The batch size a keypoint fit of `n` frames runs at: the next power of two up to
    `keypoint_solver.LOOP_FRAMES`, then the next multiple of it. The frames past `n` repeat the
    last one and are dropped from the answer (frames are fitted independently), so fits of 100
    and of 120 frames, a video's length, share one compiled program instead of compiling one
    each (seconds per new length)."""
    if n <= 1:
        return 1
    loop = keypoint_solver.LOOP_FRAMES
    return 1 << (n - 1).bit_length() if n <= loop else -(-n // loop) * loop


def _host_flat(x, batch, trailing: int, dtype=None) -> np.ndarray:
    """(*batch, *trailing) -> (`batch_bucket` (B), *trailing) on the host, broadcasting
    unbatched arrays (optionally cast), the padding frames a copy of the last.

    The observations are concrete, and each eager JAX op on a new shape would compile a
    program of its own in a user's first call."""
    x = np.asarray(x)
    tail = x.shape[x.ndim - trailing :] if trailing else ()
    x = np.broadcast_to(x, tuple(batch) + tail).reshape((-1,) + tail)
    pad = batch_bucket(x.shape[0]) - x.shape[0]
    if pad:
        x = np.concatenate([x, np.repeat(x[-1:], pad, axis=0)])
    return x if dtype is None else x.astype(dtype, copy=False)


def _flat(x, batch, trailing: int, dtype=None):
    """`_host_flat` on the device."""
    return on_device(_host_flat(x, batch, trailing, dtype))


def _calibrated_noise(fraction: float, x: np.ndarray, conf: np.ndarray, floor) -> np.ndarray:
    """(..., L) noise levels: a convention's calibrated `fraction` of each frame's (and view's)
    landmark spread (`landmark_spread`), at least `floor` (frames without landmarks)."""
    level = np.maximum(fraction * landmark_spread(x, (conf > 0).astype(x.dtype)), floor)
    return np.broadcast_to(level[..., None], conf.shape).astype(x.dtype)


def _keypoint_data(hand: Hand, obs: Observations, plan: PosePlan, theta0, tau0, dtype) -> tuple[KeypointData, bool, bool]:
    batch = plan.batch
    k2, k3 = obs.keypoints_2d, obs.keypoints_3d
    f = lambda x, t: None if x is None else _flat(x, batch, t, dtype)
    host = lambda x, t: _host_flat(x, batch, t, dtype)
    pixels = conf2 = noise2 = w2 = None
    est2 = est3 = False
    if k2 is not None:
        pixels, conf2 = host(k2.pixels, 3), host(k2.confidence, 2)
        est2 = k2.noise is None and k2.convention.noise is None
        if k2.noise is None and not est2:  # the convention's calibrated level, times each view's spread
            noise2 = on_device(_calibrated_noise(k2.convention.noise, pixels, conf2, 1e-3))
        else:
            noise2 = on_device(np.ones_like(conf2)) if est2 else f(k2.noise, 2)
        pixels, conf2 = on_device(pixels), on_device(conf2)
        w2 = on_device(np.asarray(k2.weight), dtype)
    points = conf3 = noise3 = w3 = None
    if k3 is not None:
        points, conf3 = host(k3.points, 2), host(k3.confidence, 1)
        est3 = k3.noise is None and k3.convention.noise is None
        if k3.noise is None and not est3:
            noise3 = on_device(_calibrated_noise(k3.convention.noise, points, conf3, 1e-6))
        else:
            noise3 = on_device(np.ones_like(conf3)) if est3 else f(k3.noise, 1)
        points, conf3 = on_device(points), on_device(conf3)
        w3 = on_device(np.asarray(k3.weight), dtype)
    root = np.eye(4) if obs.root is None else obs.root
    data = KeypointData(
        pixels=pixels, conf2=conf2, noise2=noise2, weight2=w2, cameras=None if k2 is None else k2.cameras,
        conv2=None if k2 is None else k2.convention, points=points, conf3=conf3, noise3=noise3, weight3=w3,
        conv3=None if k3 is None else k3.convention, known_mask=_flat(obs.known_mask, batch, 1),
        known_values=f(obs.known_values, 1), root=f(root, 2),
        init=on_device(np.zeros((batch_bucket(int(np.prod(batch))), N_DOF), dtype)) if theta0 is None else f(theta0, 1),
        start_input=None if tau0 is None else on_device(tau0, dtype),
        model2=None if k2 is None else model_arrays(hand, k2.convention, dtype),
        model3=None if k3 is None else model_arrays(hand, k3.convention, dtype),
    )
    return data, est2, est3


def fit_keypoints(hand: Hand, obs: Observations, plan: PosePlan, theta0, tau0, dtype) -> tuple[KeypointSolution, KeypointData]:
    data, est2, est3 = _keypoint_data(hand, obs, plan, theta0, tau0, dtype)
    cfg = KeypointFitConfig(
        root=plan.root, shape=plan.shape, estimate_noise2=est2, estimate_noise3=est3, loop_frames=keypoint_solver.LOOP_FRAMES,
    )
    a = lambda v: on_device(v, dtype)
    prm = KeypointFitParams(
        temperature=a(1.0 / plan.kp_prior if plan.kp_prior > 0 else np.inf), loss=on_device(loss_index(plan.loss)),
        robust_scale=a(plan.robust_scale),
        size_sigma=a(plan.size_sigma), bone_sigma=a(plan.bone_sigma), rtol=a(1e-6), xtol=a(1e-6), atol=a(1e-3),
        max_steps=on_device(plan.max_steps or KEYPOINT_MAX_STEPS, np.int32), rounds=on_device(plan.noise_rounds, np.int32),
        prior_dof=a(plan.prior_dof),
    )
    cpu = jax.default_backend() == "cpu"  # the options are XLA CPU's
    if data.init.shape[0] <= SMALL_BATCH:
        solve = _solve_keypoints_small if cpu else _solve_keypoints_small_other
    else:
        solve = _solve_keypoints_jit if cpu else _solve_keypoints_other
    solution: KeypointSolution = solve(hand, data, cfg, prm)  # pyright: ignore[reportAssignmentType]  (cacheable_jit's wrapper reads as its internal union)
    n = int(np.prod(plan.batch)) if plan.batch else 1
    if data.init.shape[0] == n:
        return solution, data
    # drop the padding frames (`batch_bucket`)
    return jax.tree_util.tree_map(lambda x: on_device(np.asarray(x)[:n]), solution), keypoint_solver.first_frames(data, n)


# ------------------------------------------------------------------------------------------
# What the answer says about the observations


# Thresholds of the consistency report.
KEYPOINT_2D_SPREAD_FRACTION = 0.15  # inlier RMS above this fraction of the landmarks' spread
KEYPOINT_3D_THRESHOLD = 10.0  # [mm]
OUTLIER_WEIGHT = 0.2  # a landmark whose robust weight falls below this is counted as rejected
INLIER_WEIGHT = 0.5
MIN_START_POINTS = {"2d": 4, "3d": 3}  # keypoints that the root's closed-form start needs (2-D: in one view)
ROOT_SD_LIMIT_DEG = 30.0
"""[deg] An estimated root whose rotation's posterior standard deviation about some axis exceeds
this (its 95% interval wider than ±60 deg) is not determined by the keypoints: landmarks along
a line (a straight finger alone) leave the turn about it to the start. Keypoint fits of a whole
hand report 1 to 10 deg."""


def keypoint_report(obs: Observations, plan: PosePlan, kp: KeypointSolution, data: KeypointData, root_cov=None):
    """Per-frame issues of the keypoint fit: (frame_ok (B,), supported (B,), messages, rms_px, rms_mm)."""
    b = kp.theta.shape[0]
    ok = np.ones(b, bool)
    supported = np.ones(b, bool)
    msgs: dict[str, list[int]] = {}

    def flag(mask, msg, unsupported=False):
        for i in np.flatnonzero(mask):
            msgs.setdefault(msg, []).append(int(i))
        ok[mask] = False
        if unsupported:
            supported[mask] = False

    rms_px = rms_mm = None
    n_data = np.zeros(b)
    fallback = np.zeros(b, bool)
    if data.pixels is not None:
        conf = np.asarray(data.conf2)
        vis = conf > 0
        n2 = vis.sum(axis=(1, 2))
        n_data += n2
        flag(n2 == 0, "keypoints_2d: no visible keypoint", unsupported=True)
        err = np.linalg.norm(np.asarray(kp.uv) - np.asarray(data.pixels), axis=-1)
        rms_px = np.sqrt(np.sum(np.where(vis, err**2, 0.0), axis=(1, 2)) / np.maximum(n2, 1))
        rms_px = np.where(n2 > 0, rms_px, np.nan)
        w = np.asarray(kp.robust2)
        inl = vis & (w >= INLIER_WEIGHT)
        rms_in = np.sqrt(np.sum(np.where(inl, err**2, 0.0), axis=(1, 2)) / np.maximum(inl.sum(axis=(1, 2)), 1))
        pix = np.asarray(data.pixels)
        centre = np.sum(np.where(vis[..., None], pix, 0.0), axis=2) / np.maximum(vis.sum(axis=2), 1)[..., None]
        spread = np.sqrt(np.sum(np.where(vis, np.sum((pix - centre[:, :, None]) ** 2, -1), 0.0), axis=(1, 2)) / np.maximum(n2, 1))
        limit = KEYPOINT_2D_SPREAD_FRACTION * spread
        # (one landmark in each view has no spread to measure against: the root's spread says
        # what such a frame leaves undetermined)
        for i in np.flatnonzero((n2 > 0) & (spread > 0) & (rms_in > limit)):
            flag(np.arange(b) == i, f"keypoints_2d: RMS error {rms_in[i]:.2f} px over the inliers at the optimum (> {limit[i]:.2f} px, "
                 f"{KEYPOINT_2D_SPREAD_FRACTION:.0%} of the landmarks' spread); the observations contradict the model or the known angles")
        rejected = (vis & (w < OUTLIER_WEIGHT)).sum(axis=(1, 2))
        flag((n2 > 0) & (rejected * 3 > n2), "keypoints_2d: more than a third of the landmarks rejected as outliers")
        depth = np.asarray(kp.depth)
        near = data.cameras.near
        for c in range(depth.shape[1]):
            behind = np.any(vis[:, c] & (depth[:, c] <= near), axis=-1)
            flag(behind, f"keypoints_2d view {c}: the fitted hand lies behind the camera (the camera faces away from it)")
        if plan.root == "estimate" and data.points is None:
            # One view's 3 landmarks fit up to 4 roots exactly (P3P), each with a small local
            # spread, so the count decides there. Several views may determine it together with
            # 3 or fewer in each: the spread's check below decides, and the fit, which then
            # starts from `Observations.root`, must explain the keypoints (`fallback`).
            few = np.asarray(kp.n_start_points) < MIN_START_POINTS["2d"]
            one = vis.any(axis=2).sum(axis=1) == 1
            flag(few & one, f"root: fewer than {MIN_START_POINTS['2d']} keypoints, all in one view; the root is not determined",
                 unsupported=True)
            fallback = few & ~one & (n2 > 0)
    if data.points is not None:
        conf = np.asarray(data.conf3)
        vis = conf > 0
        n3 = vis.sum(axis=1)
        n_data += n3
        flag(n3 == 0, "keypoints_3d: no visible keypoint", unsupported=True)
        err = np.linalg.norm(np.asarray(kp.landmarks3) - np.asarray(data.points), axis=-1) / MM
        rms_mm = np.sqrt(np.sum(np.where(vis, err**2, 0.0), axis=1) / np.maximum(n3, 1))
        rms_mm = np.where(n3 > 0, rms_mm, np.nan)
        w = np.asarray(kp.robust3)
        inl = vis & (w >= INLIER_WEIGHT)
        rms_in = np.sqrt(np.sum(np.where(inl, err**2, 0.0), axis=1) / np.maximum(inl.sum(axis=1), 1))
        for i in np.flatnonzero((n3 > 0) & (rms_in > KEYPOINT_3D_THRESHOLD)):
            flag(np.arange(b) == i, f"keypoints_3d: RMS error {rms_in[i]:.2f} mm over the inliers at the optimum (> {KEYPOINT_3D_THRESHOLD} mm); "
                 "the observations contradict the model or the known angles")
        rejected = (vis & (w < OUTLIER_WEIGHT)).sum(axis=1)
        flag((n3 > 0) & (rejected * 3 > n3), "keypoints_3d: more than a third of the landmarks rejected as outliers")
        if plan.root == "estimate":
            few = np.asarray(kp.n_start_points) < MIN_START_POINTS["3d"]
            flag(few & (n3 > 0), f"root: fewer than {MIN_START_POINTS['3d']} 3-D keypoints; the root is not determined", unsupported=True)
    # A term of weight 0 does not enter the fit: where the keypoints all have it, and no
    # silhouette of positive weight is given (the stages judge those), what is fitted (free
    # angles, the root, the size) is the prior's or the start's.
    zero = [name for name, w in (("keypoints_2d", data.weight2), ("keypoints_3d", data.weight3)) if w is not None and not float(w) > 0]
    sil = obs.silhouettes
    if len(zero) == (data.weight2 is not None) + (data.weight3 is not None) and (sil is None or not float(sil.weight) > 0):
        fitted = ~np.asarray(data.known_mask, bool).all(axis=-1) | (plan.root == "estimate") | (plan.shape != "known")
        flag((n_data > 0) & fitted, f"{', '.join(zero)}: weight 0; the keypoints do not enter the fit, whose answer is the prior's",
             unsupported=True)
    if root_cov is not None:  # (B, 3, 3) unwidened, given where the keypoints alone place the root
        cov = np.asarray(root_cov)
        finite = np.all(np.isfinite(cov), axis=(-2, -1))
        var = np.linalg.eigvalsh(np.where(finite[:, None, None], cov, 0.0))[:, -1]
        sd = np.where(finite, np.degrees(np.sqrt(np.maximum(var, 0.0))), np.nan)
        flag(supported & (n_data > 0) & ~(sd <= ROOT_SD_LIMIT_DEG), "root: the keypoints do not determine its rotation (posterior standard "
             f"deviation over {ROOT_SD_LIMIT_DEG:g} deg about one axis: landmarks along a line?)", unsupported=True)
    flag(fallback & supported & ~ok, f"root: no view sees {MIN_START_POINTS['2d']} keypoints, and the fit from Observations.root does not "
         "explain them (another minimum); the root is not determined", unsupported=True)
    return ok, supported, msgs, rms_px, rms_mm
