"""Video tracking: a hand's posture in every frame of a video, from MediaPipe's landmarks.

`track(frames, hand, camera)` detects the landmarks (`detect_landmarks`), then
`track_landmarks` turns them into angles:

1. **One batched fit** of every frame with a hand (`fit_pose_batch`-style: one compiled program,
   the frames along a leading axis): angles, the hand's rigid placement (``root="estimate"``)
   and its size, from the ``"mediapipe21"`` landmarks with their calibrated offsets, the noise
   model and the robust loss. The size is then **shared**: the frames' median size factor
   fixes the hand, and a second batched fit (started from the first) estimates the angles and
   roots with it.
2. **A temporal smoothness term**: the per-frame estimates are combined with a random-walk
   prior on the motion, ``Σ_t w_t |θ_t − θ̂_t|² + Σ_t |θ_{t+1} − θ_t|² / σ_m²`` (the MAP of a
   random walk with steps of `motion_deg` per frame observed through the per-frame fits;
   `smooth_trajectory`). A frame's weight is ``w_t = s_t / σ_t²`` with ``σ_t = 2 n_t / p_t``
   [rad], ``n_t`` its fit's estimated landmark noise [px], ``p_t`` the hand's size in the image
   (wrist to middle MCP [px]; a landmark error of n px on a bone of about p/2 px turns it by
   about 2n/p rad) and ``s_t`` MediaPipe's score. The roots are smoothed with the same
   relative weights and strength (`smooth_roots`).
3. **Frames without a hand** (none found, or a fit whose landmarks it cannot explain) get weight
   0: the smoother fills them from their neighbours (linearly inside a gap, held at the ends)
   and `Track.filled` flags them.

Pixels follow `jaxhand.camera`; the camera's frame is the world frame of the roots when its
pose is the identity (`video_camera`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from jaxhand.camera import Camera
from jaxhand.hand import Hand

from .landmark_detection import Landmarks, detect_landmarks
from .trajectory import smooth_roots, smooth_trajectory

__all__ = ["Track", "track", "track_landmarks", "video_camera"]

# A frame whose fitted landmarks miss MediaPipe's by more than this RMS (relative to the hand's
# size in the image: the wrist to middle-MCP distance) is not trusted and gets filled.
MAX_RELATIVE_RMS = 0.25
_BATCH = 32


def video_camera(width: int, height: int, *, fov_deg: float = 45.0, focal: float | None = None) -> Camera:
    """A pinhole camera for a video of `width` x `height` px: principal point at the centre,
    focal length `focal` [px] or from the vertical field of view `fov_deg`, at the world origin
    looking along +z (world = camera frame)."""
    if focal is None:
        if not 0 < fov_deg < 180:
            raise ValueError(f"fov_deg: expected a field of view in (0, 180) degrees, got {fov_deg}")
        focal = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    if not (focal > 0 and math.isfinite(focal)):
        raise ValueError(f"focal: expected a positive focal length [px], got {focal}")
    return Camera(np.array([focal, focal, width / 2, height / 2]), np.eye(4), int(width), int(height), near=0.01, far=20.0)


@dataclass(frozen=True)
class Track:
    """The outcome of `track` / `track_landmarks` for T frames (NumPy arrays).

    **Fields:**

    - `theta`: (T, 25) smoothed joint angles [rad].
    - `root`: (T, 4, 4) the hand's rigid placement in the camera's world frame (smoothed).
    - `keypoints`: (T, 25, 3) the fitted joints and tips [m] (`Kinematics.keypoints` of the
      tracked hand at `theta`, `root`).
    - `found`: (T,) bool, MediaPipe found a hand.
    - `filled`: (T,) bool, the angles come from the neighbouring frames (no hand found, or a
      fit that does not explain the landmarks).
    - `frame_theta`: (T, 25) the per-frame fits before smoothing (NaN where none).
    - `residual_px`: (T,) RMS distance of the fitted landmarks from MediaPipe's [px] (NaN where
      none).
    - `scale`: the hand's size factor, shared by all frames (1 = the default hand).
    - `side`: ``"right"`` or ``"left"``.
    - `hand`: the tracked `Hand` (mirrored for a left hand, scaled by `scale`).
    - `landmarks`: the `Landmarks` the fit used.
    """

    theta: np.ndarray
    root: np.ndarray
    keypoints: np.ndarray
    found: np.ndarray
    filled: np.ndarray
    frame_theta: np.ndarray
    residual_px: np.ndarray
    scale: float
    side: str
    hand: Hand
    landmarks: Landmarks

    def __len__(self) -> int:
        return int(self.theta.shape[0])


def _vote_side(landmarks: Landmarks) -> str:
    sides = landmarks.side[landmarks.found]
    n_right, n_left = int(np.sum(sides == "right")), int(np.sum(sides == "left"))
    return "left" if n_left > n_right else "right"


def track_landmarks(
    landmarks: Landmarks,
    hand: Hand,
    camera: Camera,
    *,
    side: str | None = None,
    motion_deg: float | None = 5.0,
    convention: str = "mediapipe21",
    progress: bool = False,
    **fit_options,
) -> Track:
    """Angles and roots of every frame from detected landmarks (see the module docstring).

    **Arguments:**

    - `landmarks`: a `Landmarks` (from `detect_landmarks`, or built from other 21-point
      landmarks in MediaPipe's order).
    - `hand`: the right-hand model to fit (its mirror image is used for a left hand).
    - `camera`: the unbatched `Camera` of the frames (its image size must match).
    - `side`: ``"right"``, ``"left"`` or None (MediaPipe's majority vote over the frames).
    - `motion_deg`: the temporal term's scale, the typical change of an angle between
      consecutive frames [deg] (smaller smooths more); None: no temporal term (the frames
      without a hand are still filled from their neighbours).
    - `convention`: the landmarks' keypoint convention (default ``"mediapipe21"``).
    - `progress`: print what each stage does.
    - `fit_options`: passed to the batched pose fit.

    **Returns:** a `Track`.

    **Raises:** `ValueError` when no frame has a hand, for images of another size than the
    camera's, a batched camera, or a bad option.
    """
    if not isinstance(landmarks, Landmarks):
        raise ValueError(f"landmarks: expected a jaxhand.fitting.Landmarks, got {type(landmarks).__name__}")
    if not isinstance(hand, Hand):
        raise ValueError(f"hand: expected a jaxhand Hand, got {type(hand).__name__}")
    if not isinstance(camera, Camera) or camera.batch_shape:
        raise ValueError("camera: expected one unbatched jaxhand.Camera (the video's)")
    if motion_deg is not None and not (math.isfinite(motion_deg) and motion_deg > 0):
        raise ValueError(f"motion_deg: expected a positive angle per frame [deg] or None, got {motion_deg!r}")
    n = len(landmarks)
    found = np.asarray(landmarks.found, bool)
    if not found.any():
        raise ValueError(f"landmarks: no hand was found in any of the {n} frames; nothing to track")
    sizes = np.asarray(landmarks.image_size)[found]
    if np.any(sizes != [camera.width, camera.height]):
        raise ValueError(
            f"camera: its image is {camera.width} x {camera.height} px but the frames are "
            f"{sorted({tuple(s) for s in sizes.tolist()})} (width, height)"
        )
    if side is None:
        side = _vote_side(landmarks)
    if side not in ("right", "left"):
        raise ValueError(f"side: expected 'right', 'left' or None, got {side!r}")
    if side != hand.skeleton.side:
        hand = hand.mirrored()

    idx = np.flatnonzero(found)
    pixels = np.asarray(landmarks.pixels)[idx]
    conf = np.asarray(landmarks.confidence)[idx]
    if progress:
        print(f"  fitting {len(idx)} frames in one batch ({side} hand, {convention} landmarks, root and size estimated)")
    fits = _fit_frames(hand, camera, pixels, conf, convention, fit_options)
    scale = float(np.median(fits["scale"][fits["ok"]])) if fits["ok"].any() else float(np.median(fits["scale"]))
    tracked = hand.scaled(scale) if abs(scale - 1.0) > 1e-9 else hand
    if progress:
        print(f"  shared size factor {scale:.3f}; refitting with it")
    fits = _fit_frames(tracked, camera, pixels, conf, convention, fit_options, init=fits)

    palm_px = np.linalg.norm(pixels[:, 9] - pixels[:, 0], axis=-1)
    ok = fits["ok"] & (fits["rms_px"] <= MAX_RELATIVE_RMS * np.maximum(palm_px, 1.0))
    if not ok.any():
        raise ValueError(f"the fit explains the landmarks in none of the {len(idx)} frames with a hand (RMS errors "
                         f"{np.round(fits['rms_px'], 1).tolist()[:8]} px ...)")
    frame_theta = np.full((n, 25), np.nan)
    frame_root = np.full((n, 4, 4), np.nan)
    residual = np.full(n, np.nan)
    weight = np.zeros(n)
    frame_theta[idx] = fits["theta"]
    frame_root[idx] = fits["root"]
    residual[idx] = fits["rms_px"]
    # Inverse variance of each frame's angles [rad^-2] (module docstring).
    sigma = np.maximum(2.0 * fits["noise_px"] / np.maximum(palm_px, 1.0), np.deg2rad(0.05))
    weight[idx] = np.where(ok, np.asarray(landmarks.score)[idx] / sigma**2, 0.0)
    has = weight > 0
    if motion_deg is None:
        theta = smooth_trajectory(np.where(has[:, None], frame_theta, 0.0), has.astype(float), 0.0)
        root = smooth_roots(np.where(has[:, None, None], frame_root, np.eye(4)), has.astype(float), 0.0)
    else:
        lam = 1.0 / np.deg2rad(motion_deg)  # smooth_trajectory's "smoothness" at these weights
        theta = smooth_trajectory(np.where(has[:, None], frame_theta, 0.0), weight, lam)
        w_med = float(np.median(weight[has]))
        root = smooth_roots(np.where(has[:, None, None], frame_root, np.eye(4)), weight / w_med, lam / np.sqrt(w_med))
    keypoints = np.asarray(tracked.kinematics(jnp.asarray(theta), jnp.asarray(root)).keypoints)
    return Track(
        theta=theta,
        root=root,
        keypoints=keypoints,
        found=found,
        filled=weight == 0,
        frame_theta=frame_theta,
        residual_px=residual,
        scale=scale,
        side=side,
        hand=tracked,
        landmarks=landmarks,
    )


def track(
    frames: Iterable | np.ndarray,
    hand: Hand,
    camera: Camera,
    *,
    mirrored: bool = False,
    video: bool = False,
    progress: bool = False,
    **kwargs,
) -> Track:
    """Track a hand through video frames: `detect_landmarks` then `track_landmarks`.

    **Arguments:**

    - `frames`: RGB frames, an array (T, H, W, 3) or an iterable of (H, W, 3) arrays (a
      generator works: frames are not kept).
    - `hand`, `camera`: as in `track_landmarks` (`video_camera` makes one from the frame size).
    - `mirrored`: the frames are mirrored (selfie camera).
    - `video`: let MediaPipe track the hand from frame to frame (its ``static_image_mode=False``).
    - `progress`: progress bar and stage messages.
    - `kwargs`: passed to `track_landmarks` (side, motion_deg, convention, fit options).

    **Returns:** a `Track`.
    """
    landmarks = detect_landmarks(frames, mirrored=mirrored, video=video, progress=progress)
    return track_landmarks(landmarks, hand, camera, progress=progress, **kwargs)


def _fit_frames(hand, camera, pixels, conf, convention, options, init=None) -> dict:
    """One batched keypoint fit of F frames (root estimated; the size too on the first pass)."""
    import equinox as eqx

    from .keypoint_conventions import keypoint_convention
    from .keypoint_solver import KeypointData, KeypointFitConfig, KeypointFitParams, solve_keypoints

    dtype = jnp.result_type(hand.skeleton.offsets.dtype, float)
    # Pad the batch to a multiple of _BATCH (copies of the last frame): one compilation serves
    # every video length up to it.
    n = pixels.shape[0]
    take = np.concatenate([np.arange(n), np.full(-n % _BATCH, n - 1)])
    pixels, conf = pixels[take], conf[take]
    init = None if init is None else {"theta": np.asarray(init["theta"])[take]}
    f = pixels.shape[0]
    seen = np.all(np.isfinite(pixels), axis=-1) & (conf > 0)
    px = jnp.asarray(np.where(seen[..., None], pixels, 0.0), dtype)[:, None]
    c2 = jnp.asarray(np.where(seen, conf, 0.0), dtype)[:, None]
    data = KeypointData(
        pixels=px, conf2=c2, noise2=jnp.ones_like(c2), weight2=jnp.asarray(1.0, dtype), cameras=Camera.stack([camera]),
        conv2=keypoint_convention(convention, dtype), points=None, conf3=None, noise3=None, weight3=None, conv3=None,
        known_mask=jnp.zeros((f, 25), bool), known_values=jnp.zeros((f, 25), dtype), root=jnp.tile(jnp.eye(4, dtype=dtype), (f, 1, 1)),
        init=jnp.zeros((f, 25), dtype) if init is None else jnp.asarray(init["theta"], dtype),
    )
    opts = {"loss": "cauchy", "max_steps": 100, "rounds": 3, "temperature": 1.0, "robust_scale": 2.0, "size_sigma": 0.1} | dict(options)
    # The second pass (`init` given: the hand already has the shared size) holds the size by a
    # tight prior: the same compiled program as the first.
    size_sigma = opts["size_sigma"] if init is None else 1e-4
    cfg = KeypointFitConfig(root="estimate", shape="scale", loss=opts["loss"], estimate_noise2=True,
                            estimate_noise3=False, max_steps=int(opts["max_steps"]), rounds=int(opts["rounds"]))
    prm = KeypointFitParams(*(jnp.asarray(x, dtype) for x in (opts["temperature"], opts["robust_scale"], size_sigma, 0.1, 1e-8, 1e-8, 1e-6)))
    sol = eqx.filter_jit(solve_keypoints)(hand, data, cfg, prm)
    uv = np.asarray(sol.uv)[:, 0]
    err = np.where(seen, np.linalg.norm(uv - np.where(seen[..., None], pixels, 0.0), axis=-1), 0.0)
    rms = np.sqrt(np.sum(err**2, axis=1) / np.maximum(seen.sum(axis=1), 1))
    theta = np.asarray(sol.theta, np.float64)
    out = {
        "theta": theta,
        "root": np.asarray(sol.root, np.float64),
        "scale": np.exp(np.asarray(sol.log_scale, np.float64)),
        "rms_px": rms,
        "noise_px": np.asarray(sol.noise2, np.float64),
        "ok": np.asarray(sol.converged) & np.all(np.isfinite(theta), axis=1),
    }
    return {k: v[:n] for k, v in out.items()}
