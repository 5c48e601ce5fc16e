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
   prior on the motion, ``Σ_t w_t |θ_t − θ̂_t|² + λ Σ_t |θ_{t+1} − θ_t|²`` (`smooth_trajectory`;
   the roots likewise, `smooth_roots`), each frame weighted by the inverse of its fit's
   estimated landmark noise (and MediaPipe's score).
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
    smoothness: float = 1.0,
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
    - `smoothness`: time scale of the temporal smoothing [frames] (0: none, gaps still filled).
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
    if not (math.isfinite(smoothness) and smoothness >= 0):
        raise ValueError(f"smoothness: expected a non-negative number of frames, got {smoothness!r}")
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
    # Inverse variance of each frame's estimate, relative to the median frame.
    noise = np.maximum(fits["noise_px"], 1e-3)
    weight[idx] = np.where(ok, np.asarray(landmarks.score)[idx] * (np.median(noise[ok]) / noise) ** 2, 0.0)
    theta = smooth_trajectory(np.where(weight[:, None] > 0, frame_theta, 0.0), weight, smoothness)
    root = smooth_roots(np.where(weight[:, None, None] > 0, frame_root, np.eye(4)), weight, smoothness)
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
    - `kwargs`: passed to `track_landmarks` (side, smoothness, convention, fit options).

    **Returns:** a `Track`.
    """
    landmarks = detect_landmarks(frames, mirrored=mirrored, video=video, progress=progress)
    return track_landmarks(landmarks, hand, camera, progress=progress, **kwargs)


def _fit_frames(hand, camera, pixels, conf, convention, options, init=None) -> dict:
    raise NotImplementedError("the batched keypoint fit (root='estimate') lands with the pose-world branch")
