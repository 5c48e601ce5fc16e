"""What `fit_pose` is told about a posture: known angles, silhouettes, 2-D and 3-D keypoints.

Every part is optional and carries its own weight; `Observations` groups them. Pixels follow the
`jaxhand.camera` convention (pixel (row i, col j) centred at ``(j + 0.5, i + 0.5)``, row 0 at the
top); 3-D points are in the world frame [m].

**Keypoints** come in a named convention (`jaxhand.fitting.keypoint_conventions`: ``"webxr25"``,
the default, our 25 joints and tips in WebXR order; ``"mediapipe21"``, ``"joints21"``,
``"mano16"``, ``"mano21"``, or a `KeypointConvention` of your own) and arrays of that
convention's length. Each landmark may carry a **confidence** in [0, 1] (a detector's score; 0
drops it) and a **noise level** (its standard deviation: pixels in 2-D, metres in 3-D) so that
residuals are measured in units of the noise and weighed against the posture prior as a
posterior (see `fit_pose`). Without a noise level, `fit_pose` estimates one per frame from the
residuals.

**Batches.** Keypoint arrays may have leading frame axes (``(*batch, C, L, 2)``, ``(*batch, L, 3)``)
with the cameras shared; `fit_pose` then fits every frame in one compiled program.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxhand._checks import array_module, is_concrete
from jaxhand.camera import Camera, stack_views
from jaxhand.compilation_cache import error_if, on_device
from jaxhand.skeleton import N_DOF

from .keypoint_conventions import KeypointConvention, keypoint_convention

__all__ = ["SilhouetteObs", "Keypoints2DObs", "Keypoints3DObs", "Observations", "checked_masks"]


def _check_weight(name: str, weight, dtype) -> Array:
    """A term's weight: a finite, non-negative scalar."""
    if not is_concrete(weight):
        w = jnp.asarray(weight, dtype)
        if w.ndim != 0:
            raise ValueError(f"{name}: expected a scalar weight, got shape {w.shape}")
        return error_if(w, ~(jnp.isfinite(w) & (w >= 0)), f"{name}: expected a finite, non-negative weight")
    w = _numbers(name, weight, dtype)
    if w.ndim != 0:
        raise ValueError(f"{name}: expected a scalar weight, got shape {w.shape}")
    if not (math.isfinite(float(w)) and float(w) >= 0):
        raise ValueError(f"{name}: expected a finite, non-negative weight, got {float(w)!r}")
    return on_device(w)


def real_floats(x, name: str):
    """`x` as a floating array (jax.numpy's default float for integers and bools), on the host
    where it is concrete; a `ValueError` naming `name` for anything but real numbers."""
    if not is_concrete(x):
        x = jnp.asarray(x)
        if jnp.issubdtype(x.dtype, jnp.complexfloating):
            raise ValueError(f"{name}: expected real numbers, got dtype {x.dtype}")
        return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))
    try:
        x = np.asarray(x)
    except ValueError:  # ragged nested lists
        raise ValueError(f"{name}: expected an array of real numbers (nested lists of one length per axis)") from None
    if not (x.dtype == np.bool_ or np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)):
        raise ValueError(f"{name}: expected real numbers, got dtype {x.dtype}")
    dtype = jax.dtypes.canonicalize_dtype(x.dtype) if np.issubdtype(x.dtype, np.floating) else jnp.result_type(float)
    return x.astype(dtype, copy=False)


def _numbers(name: str, value, dtype):
    """Concrete `value` as a NumPy array of `dtype`, or a `ValueError` naming `name` (strings,
    ragged lists, None)."""
    try:
        return np.asarray(value, dtype)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected numbers, got {value!r:.80}") from None


def _broadcast(name: str, value, shape: tuple[int, ...], dtype):
    """`value` as an array of `dtype` broadcast to `shape`, or a `ValueError` naming `name`."""
    xp = array_module(value)
    value = _numbers(name, value, dtype) if xp is np else value
    try:
        return xp.broadcast_to(xp.asarray(value, dtype), shape)
    except ValueError:
        raise ValueError(f"{name}: expected a scalar or an array broadcastable to {shape}, got shape {np.shape(value)}") from None


def _per_landmark(name: str, value, shape: tuple[int, ...], dtype, kind: str):
    """A per-landmark array broadcast to `shape`: ``kind="confidence"`` in [0, 1], ``"noise"``
    positive; both finite (checked where concrete, and under jit)."""
    xp = array_module(value)
    v = _broadcast(name, value, shape, dtype)
    ok = (v > 0) if kind == "noise" else ((v >= 0) & (v <= 1))
    ok = ok & xp.isfinite(v)
    want = "positive, finite levels" if kind == "noise" else "values in [0, 1]"
    if xp is np:
        if not bool(np.all(ok)):
            raise ValueError(f"{name}: expected {want}")
        return v
    return error_if(v, ~jnp.all(ok), f"{name}: expected {want}")


class SilhouetteObs(eqx.Module):
    """Target silhouettes from calibrated views.

    **Fields:**

    - `masks`: (C, H, W) float in [0, 1] (bool accepted), row 0 at the top, C = 1 to 4 views.
    - `cameras`: a Camera batched over the C views (H x W images; a list is stacked).
    - `weight`: () weight of the term (finite, >= 0), relative to the default that `fit_pose`
      gives it (with keypoints whose noise level is not given,
      `jaxhand.fitting.pose_stages.KEYPOINT_SILHOUETTE_GAIN` times its posterior share; lower it
      for a mask whose edge is off everywhere).
    - `edge_sigma`: [px of the masks] the prior's σ of a fitted **edge offset** per view: a
      segmentation model's mask may lie outside (dilated) or inside (eroded) the hand's outline
      by about the same distance everywhere, and `fit_pose` then fits that distance with the
      posture (``PoseFit.edge_offset``), under a Gaussian prior of this width. 0 (the
      default) takes every mask's edge as exact. Worth it for masks off by a pixel or more;
      on a good mask it costs a little of the root's accuracy (`jaxhand.fitting.pose_fit`).
    - `edge_offset`: (C,) [px of the masks] each view's known edge offset (a scalar is
      broadcast; default 0), or with `edge_sigma` > 0 the prior's mean: a segmentation model
      whose masks lie about as far off in every frame (a video) is read best by fitting the
      offset on some frames, taking their median and fitting every frame with it given (an
      offset of a fraction of a pixel is better left at 0).
    - `valid`: (C, H, W) bool, the pixels the mask speaks for, or None (every pixel). The fit
      and its IoU report ignore the others, in the target and in the model alike: a forearm
      that the segmentation keeps and the model lacks (`forearm_cut` draws the half-plane past
      the wrist from the landmarks), an occluding object, a sleeve.
    """

    masks: Float[Array, "C H W"]
    cameras: Camera
    weight: Float[Array, ""]
    edge_sigma: float = eqx.field(static=True)
    edge_offset: Float[Array, " C"]
    valid: Float[Array, "C H W"] | None

    def __init__(
        self, masks: ArrayLike, cameras: Camera | Sequence[Camera], weight: float = 1.0, edge_sigma: float = 0.0,
        edge_offset: ArrayLike = 0.0, valid: ArrayLike | None = None,
    ):
        cams, _ = stack_views(cameras, "SilhouetteObs.cameras")
        masks = checked_masks("SilhouetteObs.masks", masks)
        if masks.ndim == 2:
            masks = masks[None]
        n = cams.batch_shape[0]
        if masks.ndim != 3 or masks.shape[0] != n:
            raise ValueError(f"SilhouetteObs.masks: expected shape (C={n}, H, W), one mask per camera, got {masks.shape}")
        if not 1 <= n <= 4:
            raise ValueError(f"SilhouetteObs: expected 1 to 4 views, got {n}")
        if masks.shape[1:] != (cams.height, cams.width):
            raise ValueError(
                f"SilhouetteObs.masks: masks of the wrong size {masks.shape[1:]} (H, W); the cameras' images are "
                f"({cams.height}, {cams.width})"
            )
        self.masks = masks = on_device(masks)
        self.cameras = cams
        self.weight = _check_weight("SilhouetteObs.weight", weight, masks.dtype)
        try:
            sigma = float(edge_sigma)
        except (TypeError, ValueError):
            raise ValueError(f"SilhouetteObs.edge_sigma: expected a number of pixels (>= 0), got {edge_sigma!r}") from None
        if not (math.isfinite(sigma) and sigma >= 0):
            raise ValueError(f"SilhouetteObs.edge_sigma: expected a finite number of pixels >= 0, got {edge_sigma!r}")
        self.edge_sigma = sigma
        try:
            offset = np.broadcast_to(np.asarray(edge_offset, np.float64), (n,))
        except (TypeError, ValueError):
            raise ValueError(f"SilhouetteObs.edge_offset: expected a number of pixels or one per view ({n}), got {edge_offset!r}") from None
        if not np.all(np.isfinite(offset)):
            raise ValueError(f"SilhouetteObs.edge_offset: expected finite offsets [px], got {edge_offset!r}")
        self.edge_offset = on_device(offset, masks.dtype)
        self.valid = None if valid is None else _check_valid(valid, masks)


def checked_masks(name: str, masks):
    """`masks` as a floating array of values in [0, 1] (bool and integers accepted), on the host
    where concrete: anything but real numbers, NaN or a value outside [0, 1] is refused with a
    `ValueError` naming `name`; values within 1e-6 of the range are clipped (an interpolated
    mask may overshoot by rounding). Traced masks are not checked."""
    masks = real_floats(masks, name)
    if not is_concrete(masks):
        return masks
    host = np.asarray(masks)
    if host.size and not np.all((host >= -1e-6) & (host <= 1 + 1e-6)):  # NaN fails too
        raise ValueError(
            f"{name}: expected values in [0, 1] (or bool), got min {np.nanmin(host):g}, max "
            f"{np.nanmax(host):g}{' and NaN' if np.isnan(host).any() else ''}"
        )
    return np.clip(host, 0.0, 1.0)


def _check_valid(valid, masks) -> Array:
    """`SilhouetteObs.valid` as a float 0/1 array like `masks`, or a clear error."""
    v = np.asarray(valid)
    if v.ndim == 2:
        v = v[None]
    if v.shape != masks.shape:
        raise ValueError(f"SilhouetteObs.valid: expected one bool image per mask, shape {tuple(masks.shape)}, got {np.shape(valid)}")
    if v.dtype != bool:
        if not (np.issubdtype(v.dtype, np.number) and np.all(np.isin(v, (0, 1)))):
            raise ValueError("SilhouetteObs.valid: expected bool pixels (True where the mask speaks for the hand)")
        v = v.astype(bool)
    empty = [k for k in range(v.shape[0]) if not v[k].any()]
    if empty:
        raise ValueError(f"SilhouetteObs.valid: view(s) {empty} have no valid pixel; leave such a view out")
    return on_device(v, masks.dtype)


class Keypoints2DObs(eqx.Module):
    """2-D keypoints (landmarks of a convention) seen by calibrated cameras.

    **Fields:**

    - `pixels`: (*batch, C, L, 2) observed ``(u, v)`` [px of each camera's image] (0 where unseen).
    - `visible`: (*batch, C, L) bool (default: finite pixels).
    - `confidence`: (*batch, C, L) in [0, 1] (default 1; 0 where unseen).
    - `noise`: (*batch, C, L) noise level [px], or None (estimated by `fit_pose`).
    - `cameras`: a Camera batched over the C views (shared by every frame).
    - `weight`: () weight of the term (finite, >= 0; 1 is the posterior).
    - `convention`: the `KeypointConvention` (L landmarks).
    - `side`: ``"right"``, ``"left"`` or None (not said): the side of the hand the landmarks are
      of (a detector's `Landmarks.side`); `fit_pose` refuses a hand of the other side.
    """

    pixels: Float[Array, "*batch C L 2"]
    visible: Bool[Array, "*batch C L"]
    confidence: Float[Array, "*batch C L"]
    noise: Float[Array, "*batch C L"] | None
    cameras: Camera
    weight: Float[Array, ""]
    convention: KeypointConvention
    side: str | None = eqx.field(static=True)

    def __init__(
        self,
        pixels: ArrayLike,
        cameras,
        visible: ArrayLike | None = None,
        weight: float = 1.0,
        *,
        convention: str | KeypointConvention = "webxr25",
        confidence: ArrayLike | None = None,
        noise: ArrayLike | float | None = None,
        side=None,
    ):
        """**Arguments:** `pixels` (*batch, C, L, 2) [px] (or (*batch, L, 2) with one camera);
        `cameras` a Camera or a list of C; `visible` (*batch, C, L) bool; `weight`; `convention`
        (a name or a `KeypointConvention`); `confidence` (*batch, C, L) in [0, 1]; `noise` the
        landmarks' noise level [px] (a scalar or broadcastable to (*batch, C, L); None: estimate);
        `side` ``"right"``, ``"left"``, None, or a detector's per-frame sides (`Landmarks.side`,
        which must agree)."""
        cams, _ = stack_views(cameras, "Keypoints2DObs.cameras")
        conv = keypoint_convention(convention)
        pixels = real_floats(pixels, "Keypoints2DObs.pixels")
        n, lm = cams.batch_shape[0], len(conv)
        if pixels.shape[-3:] != (n, lm, 2):
            if n == 1 and pixels.ndim >= 2 and pixels.shape[-2:] == (lm, 2):
                pixels = pixels[..., None, :, :]
            else:
                raise ValueError(
                    f"Keypoints2DObs.pixels: expected shape (*batch, C={n}, L={lm}, 2) for convention {conv.name!r} "
                    f"(or (*batch, {lm}, 2) with one camera), got {pixels.shape}"
                )
        shape = pixels.shape[:-1]
        xp = array_module(pixels, visible, confidence, noise)
        finite = xp.all(xp.isfinite(pixels), axis=-1)
        if visible is None:
            vis = finite
        else:
            vis = xp.asarray(visible)
            if vis.dtype != np.bool_:
                raise ValueError(f"Keypoints2DObs.visible: expected a bool array, got {vis.dtype}")
            if vis.shape != shape and n == 1 and vis.shape == shape[:-2] + (lm,):
                vis = vis[..., None, :]
            if vis.shape != shape:
                raise ValueError(f"Keypoints2DObs.visible: expected shape {shape}, got {vis.shape}")
            vis = vis & finite
        conf = (xp.ones(shape, pixels.dtype) if confidence is None
                else _broadcast("Keypoints2DObs.confidence", confidence, np.shape(confidence), pixels.dtype))
        if confidence is not None and n == 1 and conf.shape == shape[:-2] + (lm,):
            conf = conf[..., None, :]
        conf = _broadcast("Keypoints2DObs.confidence", conf, shape, pixels.dtype)  # named before the mask meets it
        conf = _per_landmark("Keypoints2DObs.confidence", xp.where(vis, conf, 0.0), shape, pixels.dtype, "confidence")
        self.pixels = on_device(xp.where(vis[..., None], pixels, 0.0))
        self.visible = on_device(vis)
        self.confidence = on_device(xp.where(vis, conf, 0.0))
        if noise is not None and n == 1 and np.ndim(noise) >= 2 and np.shape(noise) == shape[:-2] + (lm,):
            noise = xp.asarray(noise)[..., None, :]  # (*batch, L) with one camera, as for `confidence`
        self.noise = None if noise is None else on_device(_per_landmark("Keypoints2DObs.noise", noise, shape, pixels.dtype, "noise"))
        self.cameras = cams
        self.weight = _check_weight("Keypoints2DObs.weight", weight, pixels.dtype)
        self.convention = conv
        self.side = _check_side("Keypoints2DObs.side", side)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.pixels.shape[:-3])


class Keypoints3DObs(eqx.Module):
    """3-D keypoints (landmarks of a convention) in the world frame.

    **Fields:**

    - `points`: (*batch, L, 3) [m] (0 where missing).
    - `visible`: (*batch, L) bool (default: finite points).
    - `confidence`: (*batch, L) in [0, 1] (default 1; 0 where missing).
    - `noise`: (*batch, L) noise level [m], or None (estimated by `fit_pose`).
    - `weight`: () weight of the term (finite, >= 0).
    - `convention`: the `KeypointConvention` (L landmarks).
    - `side`: ``"right"``, ``"left"`` or None (not said): the side of the hand the keypoints are
      of; `fit_pose` refuses a hand of the other side.
    """

    points: Float[Array, "*batch L 3"]
    visible: Bool[Array, "*batch L"]
    confidence: Float[Array, "*batch L"]
    noise: Float[Array, "*batch L"] | None
    weight: Float[Array, ""]
    convention: KeypointConvention
    side: str | None = eqx.field(static=True)

    def __init__(
        self,
        points: ArrayLike,
        visible: ArrayLike | None = None,
        weight: float = 1.0,
        *,
        convention: str | KeypointConvention = "webxr25",
        confidence: ArrayLike | None = None,
        noise: ArrayLike | float | None = None,
        side=None,
    ):
        """**Arguments:** `points` (*batch, L, 3) [m]; `visible` (*batch, L) bool; `weight`;
        `convention`; `confidence` (*batch, L) in [0, 1]; `noise` [m] (None: estimate); `side`
        ``"right"``, ``"left"`` or None."""
        conv = keypoint_convention(convention)
        points = real_floats(points, "Keypoints3DObs.points")
        lm = len(conv)
        if points.ndim < 2 or points.shape[-2:] != (lm, 3):
            raise ValueError(f"Keypoints3DObs.points: expected shape (*batch, L={lm}, 3) for convention {conv.name!r}, got {points.shape}")
        shape = points.shape[:-1]
        xp = array_module(points, visible, confidence, noise)
        finite = xp.all(xp.isfinite(points), axis=-1)
        if visible is None:
            vis = finite
        else:
            vis = xp.asarray(visible)
            if vis.shape != shape or vis.dtype != np.bool_:
                raise ValueError(f"Keypoints3DObs.visible: expected a bool array of shape {shape}, got {vis.shape} {vis.dtype}")
            vis = vis & finite
        conf = xp.ones(shape, points.dtype) if confidence is None else _broadcast("Keypoints3DObs.confidence", confidence, shape, points.dtype)
        conf = _per_landmark("Keypoints3DObs.confidence", xp.where(vis, conf, 0.0), shape, points.dtype, "confidence")
        self.points = on_device(xp.where(vis[..., None], points, 0.0))
        self.visible = on_device(vis)
        self.confidence = on_device(conf)
        self.noise = None if noise is None else on_device(_per_landmark("Keypoints3DObs.noise", noise, shape, points.dtype, "noise"))
        self.weight = _check_weight("Keypoints3DObs.weight", weight, points.dtype)
        self.convention = conv
        self.side = _check_side("Keypoints3DObs.side", side)

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.points.shape[:-2])


def _check_side(name: str, side) -> str | None:
    """`side` as ``"right"``, ``"left"`` or None: a name, or a detector's per-frame sides
    (`Landmarks.side`, ``""`` where no hand was found), which must agree."""
    if side is None:
        return None
    if isinstance(side, str):
        values = {side}
    else:
        a = np.asarray(side)
        if a.dtype.kind not in "US":
            raise ValueError(f"{name}: expected 'right', 'left', None or an array of them (a detector's Landmarks.side), got {side!r}")
        values = {str(v) for v in np.unique(a)} - {""}
        if not values:
            return None
    if not values <= {"right", "left"}:
        raise ValueError(f"{name}: expected 'right', 'left' or None, got {sorted(values)}")
    if len(values) > 1:
        raise ValueError(f"{name}: the frames hold both right and left hands; fit each side with its own hand "
                         "(`hand.mirrored()` for the left) and keypoints")
    return values.pop()


def _check_root(root) -> Array:
    root = real_floats(root, "Observations.root")
    if root.ndim < 2 or root.shape[-2:] != (4, 4):
        raise ValueError(f"Observations.root: expected shape (*batch, 4, 4), got {root.shape}")
    if is_concrete(root):
        r = np.asarray(root, float)
        if not np.all(np.isfinite(r)):
            raise ValueError("Observations.root: contains NaN or inf")
        rot = r[..., :3, :3]
        ortho = np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max() if rot.size else 0.0
        if ortho > 1e-4 or np.any(np.linalg.det(rot) <= 0) or np.abs(r[..., 3, :] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
            raise ValueError("Observations.root: expected rigid transforms (an orthonormal rotation with det +1, bottom row 0 0 0 1)")
        return on_device(root)
    return error_if(root, ~jnp.all(jnp.isfinite(root)), "Observations.root: contains NaN or inf")


class Observations(eqx.Module):
    """Everything known about one posture (or a batch of frames), for `fit_pose`. Every part
    is optional.

    **Fields:**

    - `known_mask`: (25,) or (*batch, 25) bool, True where the angle is known (held exactly).
    - `known_values`: (25,) or (*batch, 25) the known angles [rad] (ignored where unknown).
    - `silhouettes`: a `SilhouetteObs` or None.
    - `keypoints_2d`: a `Keypoints2DObs` or None.
    - `keypoints_3d`: a `Keypoints3DObs` or None.
    - `root`: optional (4, 4) or (*batch, 4, 4) rigid world transform of the hand: known with
      ``fit_pose(root="known")`` (default identity), the start's fallback otherwise. NaN and
      non-rigid matrices are refused.
    """

    known_mask: Bool[Array, "*batch 25"]
    known_values: Float[Array, "*batch 25"]
    silhouettes: SilhouetteObs | None
    keypoints_2d: Keypoints2DObs | None
    keypoints_3d: Keypoints3DObs | None
    root: Float[Array, "*batch 4 4"] | None

    def __init__(
        self,
        *,
        known_mask: ArrayLike | None = None,
        known_values: ArrayLike | None = None,
        silhouettes: SilhouetteObs | None = None,
        keypoints_2d: Keypoints2DObs | None = None,
        keypoints_3d: Keypoints3DObs | None = None,
        root: ArrayLike | None = None,
    ):
        if (known_mask is None) != (known_values is None):
            raise ValueError("Observations: known_mask and known_values must be given together")
        if known_mask is None:
            known_mask = np.zeros(N_DOF, bool)
            known_values = np.zeros(N_DOF)
        xp = array_module(known_mask, known_values)
        known_mask = xp.asarray(known_mask)
        known_values = real_floats(known_values, "Observations.known_values")
        if known_mask.ndim < 1 or known_mask.shape[-1] != N_DOF or known_mask.dtype != np.bool_:
            raise ValueError(f"Observations.known_mask: expected a bool array of shape (*batch, {N_DOF}), got {known_mask.shape} {known_mask.dtype}")
        if known_values.ndim < 1 or known_values.shape[-1] != N_DOF:
            raise ValueError(f"Observations.known_values: expected shape (*batch, {N_DOF}), got {known_values.shape}")
        try:
            np.broadcast_shapes(known_mask.shape, known_values.shape)
        except ValueError:
            raise ValueError(
                f"Observations.known_values: shape {known_values.shape} does not broadcast with known_mask's {known_mask.shape}"
            ) from None
        known_values = xp.where(known_mask, known_values, 0.0).astype(known_values.dtype)
        if xp is np and not np.all(np.isfinite(known_values)):
            raise ValueError("Observations.known_values: NaN or inf where known_mask is True")
        for name, obs, cls in (
            ("silhouettes", silhouettes, SilhouetteObs),
            ("keypoints_2d", keypoints_2d, Keypoints2DObs),
            ("keypoints_3d", keypoints_3d, Keypoints3DObs),
        ):
            if obs is not None and not isinstance(obs, cls):
                raise ValueError(f"Observations.{name}: expected a {cls.__name__} or None, got {type(obs).__name__}")
        shapes = {tuple(o.batch_shape) for o in (keypoints_2d, keypoints_3d) if o is not None}
        if len(shapes) > 1:
            raise ValueError(f"Observations: keypoints_2d and keypoints_3d must share their batch shape, got {sorted(shapes)}")
        if root is not None:
            root = _check_root(root)
        self.known_mask = on_device(known_mask)
        self.known_values = on_device(known_values)
        self.silhouettes = silhouettes
        self.keypoints_2d = keypoints_2d
        self.keypoints_3d = keypoints_3d
        self.root = root
        batch = self.batch_shape
        for name, arr, trailing in (("known_mask", known_mask, 1), ("known_values", known_values, 1), ("root", root, 2)):
            if arr is None:
                continue
            lead = tuple(arr.shape[: arr.ndim - trailing])
            if lead and lead != batch:
                raise ValueError(f"Observations.{name}: batch shape {lead} does not match the keypoints' {batch}")
        if batch and silhouettes is not None:
            raise ValueError("Observations: batched (multi-frame) observations take keypoints only, not silhouettes")

    @property
    def batch_shape(self) -> tuple[int, ...]:
        """The frames' leading axes (from the keypoints; () for one posture)."""
        for o in (self.keypoints_2d, self.keypoints_3d):
            if o is not None:
                return o.batch_shape
        for arr, trailing in ((self.known_mask, 1), (self.root, 2)):
            if arr is not None and arr.ndim > trailing:
                return tuple(arr.shape[: arr.ndim - trailing])
        return ()

    @property
    def n_known(self) -> int:
        return int(np.sum(np.asarray(self.known_mask)))
