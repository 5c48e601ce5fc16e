"""Calibrating a keypoint convention: where a detector's landmarks sit on the model.

`calibrate_convention` takes paired data, a detector's landmarks (2-D pixels in calibrated views,
or 3-D points) of hands in **known** postures and placements (renders of the model at known
angles, a motion-capture session, a glove), and fits each landmark's offset in its anchor's
frame and its blend weight toward its partner (`jaxhand.fitting.keypoint_conventions`), so that
the model's landmarks reproduce the detector's. Each landmark is independent given the
postures: ``L`` small problems, solved together as one least-squares fit (optimistix
Levenberg-Marquardt) with a robust loss by reweighting between solves (a detector misses now and
then), and weak priors toward zero offset (σ = `offset_sigma`) and toward the convention's
current blend (σ = 0.5), so a landmark that the data barely constrain stays put.

The result carries the error per landmark before and after, on the data given: hold out some
postures and check the calibrated convention on them (the shipped MediaPipe offsets were made
that way, see ``fitting/data/keypoint_conventions.json``).
"""

from __future__ import annotations

import math
import numbers

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from jaxhand._checks import check_rigid
from jaxhand.camera import Camera, stack_views
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.hand import Hand
from jaxhand.kinematics import forward_kinematics
from jaxhand.skeleton import N_DOF

from .bounded_angles import bounded_angles, unbounded_angles
from .keypoint_conventions import KeypointConvention, keypoint_convention, keypoint_frames, landmark_spread, rest_keypoint_frames
from .robust import check_loss, robust_weight

__all__ = ["ConventionCalibration", "calibrate_convention"]

_UNIT = 0.01  # offsets are solved for in centimetres (the parameters are then O(1))
_MM = 1e-3


class ConventionCalibration(eqx.Module):
    """The outcome of `calibrate_convention`.

    **Fields:**

    - `convention`: the calibrated `KeypointConvention`.
    - `rms_before`, `rms_after`: (L,) RMS error of each landmark on the data given, with the
      convention as it was and as calibrated [px in 2-D, m in 3-D].
    - `median_before`, `median_after`: () median landmark error over all observations [px or m].
    - `n_observations`: (L,) observations of each landmark used.
    - `units`: ``"px"`` or ``"m"``.
    """

    convention: KeypointConvention
    rms_before: Float[Array, " L"]
    rms_after: Float[Array, " L"]
    median_before: Float[Array, ""]
    median_after: Float[Array, ""]
    n_observations: Float[Array, " L"]
    units: str = eqx.field(static=True)


def _model(params, frames, rest, conv: KeypointConvention, sign, fit_blend):
    """Landmarks (N, L, 3) of every frame for the parameters (L, 4): offset [cm] and blend."""
    r, p = frames
    rest_r, rest_p = rest
    a = np.asarray(conv.anchors)
    c = np.asarray(conv.partner_or_anchor)
    o1 = params[:, :3] * _UNIT * jnp.asarray([sign, 1.0, 1.0], params.dtype)
    has_partner = jnp.asarray(np.asarray(conv.partners) >= 0)
    beta = jnp.where(has_partner, bounded_angles(params[:, 3], jnp.zeros_like(params[:, 3]), jnp.ones_like(params[:, 3])), 0.0)
    if not fit_blend:
        beta = jnp.asarray(conv.blend, params.dtype)
    world = rest_p[a] + jnp.einsum("lij,lj->li", rest_r[a], o1)
    o2 = jnp.einsum("lji,lj->li", rest_r[c], world - rest_p[c])
    q1 = p[:, a] + jnp.einsum("nlij,lj->nli", r[:, a], o1)
    q2 = p[:, c] + jnp.einsum("nlij,lj->nli", r[:, c], o2)
    return (1.0 - beta)[None, :, None] * q1 + beta[None, :, None] * q2, beta


def _errors(params, args):
    """Per observation errors: (N, C, L, 2) [px] or (N, 1, L, 3) [m]."""
    frames, rest, conv, sign, fit_blend, cams, target = args
    q, _ = _model(params, frames, rest, conv, sign, fit_blend)
    if cams is None:
        return (q - target[:, 0])[:, None] / _MM  # [mm]: weighed against the priors like pixels

    def one(cam):
        x = q @ cam.world_to_camera[:3, :3].T + cam.world_to_camera[:3, 3]
        z = jnp.where(jnp.abs(x[..., 2]) > 1e-9, x[..., 2], 1e-9)
        f = cam.intrinsics
        return jnp.stack([f[0] * x[..., 0] / z + f[2], f[1] * x[..., 1] / z + f[3]], -1)

    uv = jax.vmap(one, out_axes=1)(cams)  # (N, C, L, 2)
    return uv - target


def _residuals(y, args):
    *inner, weights, prior_rows = args
    lm = weights.shape[-1]
    params = y.reshape(lm, 4)
    err = _errors(params, tuple(inner))
    r = (jnp.sqrt(weights)[..., None] * err).reshape(-1)
    offset_sigma, blend0, blend_sigma = prior_rows
    prior = jnp.concatenate([params[:, :3].reshape(-1) * _UNIT / offset_sigma, (params[:, 3] - blend0) / blend_sigma])
    return jnp.concatenate([r, prior])


@cacheable_jit
def _solve(y0, args, max_steps):
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6, linear_solver=lx.Normal(lx.Cholesky()))
    sol = optx.least_squares(_residuals, solver, y0, args=args, max_steps=max_steps, throw=False)
    return sol.value, sol.result


@cacheable_jit
def _frames_of(skeleton, thetas, roots):
    return keypoint_frames(forward_kinematics(skeleton, thetas, roots))


def calibrate_convention(
    hand: Hand,
    convention: str | KeypointConvention,
    thetas: ArrayLike,
    *,
    roots: ArrayLike | None = None,
    pixels: ArrayLike | None = None,
    cameras: Camera | list[Camera] | None = None,
    points: ArrayLike | None = None,
    visible: ArrayLike | None = None,
    fit_blend: bool = True,
    loss: str = "cauchy",
    offset_sigma: float = 0.03,
    rounds: int = 3,
    max_steps: int = 100,
    name: str | None = None,
    calibration: str | None = None,
) -> ConventionCalibration:
    """Fit a convention's landmark offsets (and blends) to a detector's landmarks at known
    postures (see the module docstring).

    **Arguments:**

    - `hand`: the model the landmarks are calibrated on (its skeleton and side).
    - `convention`: the convention to calibrate (a name or a `KeypointConvention`): its anchors
      and partners are kept, its offsets and blends are the start.
    - `thetas`: (N, 25) the known postures [rad].
    - `roots`: (N, 4, 4) or (4, 4) the hand's known rigid transforms (default identity).
    - `pixels`: (N, C, L, 2) [px] (or (N, L, 2) with one camera) the detector's 2-D landmarks
      in `cameras`; or `points`: (N, L, 3) [m] 3-D landmarks (world frame). One of the two.
    - `visible`: (N, C, L) or (N, L) bool: which observations to use (default: finite ones).
    - `fit_blend`: also fit the blend weights of landmarks that have a partner.
    - `loss`: the robust loss of the reweighting rounds (`jaxhand.fitting.robust`), scaled to
      3 times the median error of the previous round; `rounds`: solves (the first plain).
    - `offset_sigma`: [m] the prior's width on each offset component.
    - `max_steps`: Levenberg-Marquardt steps per round.
    - `name`, `calibration`: the calibrated convention's name (default: the input's) and its
      description of the calibration (default: a summary of the data and errors).

    **Returns:** a `ConventionCalibration`.

    **Raises:** `ValueError` for inconsistent shapes, NaN in `thetas`, `roots` that are not
    rigid, both or neither of `pixels` and `points`, a landmark with no observation at all, or a
    bad option (`loss`, `offset_sigma`, `rounds`, `max_steps`).
    """
    if not isinstance(hand, Hand):
        raise ValueError(f"hand: expected a jaxhand Hand, got {type(hand).__name__}")
    conv = keypoint_convention(convention)
    check_loss(loss)
    if isinstance(offset_sigma, bool) or not isinstance(offset_sigma, numbers.Real) or not (math.isfinite(offset_sigma) and offset_sigma > 0):
        raise ValueError(f"offset_sigma: expected a finite width > 0 [m], got {offset_sigma!r}")
    for name, v in (("rounds", rounds), ("max_steps", max_steps)):
        if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
            raise ValueError(f"{name}: expected a positive integer, got {v!r}")
    dtype = jnp.result_type(hand.skeleton.offsets.dtype, float)
    thetas = jnp.asarray(thetas, dtype)
    if thetas.ndim != 2 or thetas.shape[1] != N_DOF:
        raise ValueError(f"thetas: expected shape (N, {N_DOF}), got {thetas.shape}")
    if not np.all(np.isfinite(np.asarray(thetas))):
        raise ValueError("thetas: contains NaN or inf")
    n, lm = thetas.shape[0], len(conv)
    if (pixels is None) == (points is None):
        raise ValueError("calibrate_convention: give exactly one of pixels= (with cameras=) and points=")
    if roots is not None:
        if np.shape(roots) not in ((4, 4), (n, 4, 4)):
            raise ValueError(f"roots: expected shape (N={n}, 4, 4) or (4, 4), got {np.shape(roots)}")
        check_rigid("roots", roots)
    roots = jnp.broadcast_to(jnp.eye(4, dtype=dtype) if roots is None else jnp.asarray(roots, dtype), (n, 4, 4))
    if pixels is not None:
        if cameras is None:
            raise ValueError("calibrate_convention: pixels= needs cameras=")
        cams, _ = stack_views(cameras, "cameras")
        target = jnp.asarray(pixels, dtype)
        c = cams.batch_shape[0]
        if target.ndim == 3 and c == 1:
            target = target[:, None]
        if target.shape != (n, c, lm, 2):
            raise ValueError(f"pixels: expected shape (N={n}, C={c}, L={lm}, 2) for convention {conv.name!r}, got {target.shape}")
        units = "px"
    else:
        cams = None
        target = jnp.asarray(points, dtype)
        if target.shape != (n, lm, 3):
            raise ValueError(f"points: expected shape (N={n}, L={lm}, 3) for convention {conv.name!r}, got {target.shape}")
        target = target[:, None]
        units = "m"
    finite = jnp.all(jnp.isfinite(target), -1)
    if visible is not None:
        vis = jnp.asarray(visible, bool)
        if vis.shape != finite.shape and vis.shape == (n, lm):  # the same in every view
            vis = jnp.broadcast_to(vis[:, None], finite.shape)
        if vis.shape != finite.shape:
            raise ValueError(f"visible: expected shape {finite.shape[:1] + finite.shape[2:] if cams is None else finite.shape}, got {vis.shape}")
        finite = finite & vis
    count = np.asarray(jnp.sum(finite, axis=(0, 1)))
    if np.any(count == 0):
        missing = [conv.names[i] for i in np.flatnonzero(count == 0)]
        raise ValueError(f"calibrate_convention: no observation of landmarks {missing}")
    target = jnp.where(finite[..., None], target, 0.0)
    frames = _frames_of(hand.skeleton, thetas, roots)
    rest = tuple(jnp.asarray(x, dtype) for x in rest_keypoint_frames(hand.skeleton))
    sign = hand.skeleton.abduction_sign
    blend0 = jnp.asarray(conv.blend, dtype)
    start = jnp.concatenate(
        [jnp.asarray(conv.offsets, dtype) / _UNIT, unbounded_angles(blend0, jnp.zeros_like(blend0), jnp.ones_like(blend0))[:, None]], -1
    )
    blend_start = start[:, 3]
    inner = (frames, rest, conv, sign, fit_blend, cams, target)
    weights = finite.astype(dtype)
    prior_rows = (jnp.asarray(offset_sigma, dtype), blend_start, jnp.asarray(0.5 * np.pi, dtype))

    def landmark_errors(params):
        e = jnp.linalg.norm(_errors(params.reshape(lm, 4), inner), axis=-1) * (_MM if cams is None else 1.0)
        return jnp.where(finite, e, jnp.nan)

    y = start.reshape(-1)
    before = landmark_errors(y)
    for r in range(max(1, int(rounds))):
        if r > 0:
            e = landmark_errors(y)
            scale = 3.0 * jnp.nanmedian(e)
            weights = jnp.where(finite, robust_weight(loss, jnp.nan_to_num(e / scale) ** 2, 1.0), 0.0)
        y, _ = _solve(y, inner + (weights, prior_rows), int(max_steps))
    params = y.reshape(lm, 4)
    after = landmark_errors(y)
    _, beta = _model(params, frames, rest, conv, sign, fit_blend)
    offsets = params[:, :3] * _UNIT
    rms = lambda e: jnp.sqrt(jnp.nanmean(e**2, axis=(0, 1)))
    text = calibration or (
        f"calibrate_convention on {n} postures ({'3-D points' if cams is None else f'{cams.batch_shape[0]} view(s)'}): "
        f"median landmark error {float(jnp.nanmedian(before)):.4g} -> {float(jnp.nanmedian(after)):.4g} {units}"
    )
    blend = jnp.where(jnp.asarray(np.asarray(conv.partners) >= 0), beta, 0.0)
    # the noise level per coordinate relative to each frame's landmark spread, median-based (a
    # 2-D Gaussian error's norm has median σ √(2 ln 2), a 3-D one about 1.538 σ)
    spread = landmark_spread(target, finite)  # (N, C) [px] or (N, 1) [m]
    rel = after / jnp.where(spread > 0, spread, jnp.nan)[..., None]
    median_norm = np.sqrt(2 * np.log(2)) if cams is not None else 1.5382
    noise = float(jnp.nanmedian(rel)) / median_norm
    new = conv.replace(name=name or conv.name, offsets=offsets, blend=blend, calibration=text,
                       noise=noise if np.isfinite(noise) and noise > 0 else None)
    return ConventionCalibration(
        convention=new,
        rms_before=rms(before),
        rms_after=rms(after),
        median_before=jnp.nanmedian(before),
        median_after=jnp.nanmedian(after),
        n_observations=jnp.asarray(count, dtype),
        units=units,
    )
