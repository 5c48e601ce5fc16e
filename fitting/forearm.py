"""The forearm in a hand mask: which pixels speak for the hand, and a forearm to test that with.

A segmentation model segments skin, or a person: its mask of a hand goes on up the forearm,
which the hand model lacks (its mesh ends a few centimetres past the wrist). Fitted as it is,
such a mask pulls the hand down the arm. `forearm_cut` draws, from the landmarks, the pixels on
the fingers' side of the wrist (`SilhouetteObs.valid`): the fit then ignores the rest in the
target and in the model alike, and the outline of the hand is all it compares.

`forearm_mesh` is a forearm for synthetic masks: an elliptic cone joined to the model's wrist,
as wide and as thick as the mesh's wrist, along the palm's long axis.
"""

from __future__ import annotations

import math

import numpy as np

from jaxhand._checks import check_rigid, check_trailing_shape
from jaxhand._numbers import is_integer, is_real_number
from jaxhand.camera import Camera
from jaxhand.hand import Hand
from jaxhand.skeleton import KEYPOINT_NAMES, Skeleton, default_skeleton

from .keypoint_conventions import KeypointConvention, keypoint_convention, rest_keypoint_frames

__all__ = ["forearm_cut", "forearm_mesh"]

_WRIST, _KNUCKLE = KEYPOINT_NAMES.index("W"), KEYPOINT_NAMES.index("M2")  # the wrist, the middle finger's MCP
_INDEX, _LITTLE = KEYPOINT_NAMES.index("I2"), KEYPOINT_NAMES.index("L2")
MIN_AXIS = 0.25
"""A view whose wrist-to-knuckle segment is shorter than this share of the landmarks' extent
keeps every pixel: the palm points at the camera there, and the wrist's line is not seen."""


def _axis_landmarks(convention: KeypointConvention) -> tuple[int, int]:
    """Indices of the convention's wrist and middle-MCP landmarks."""
    try:
        return convention.anchors.index(_WRIST), convention.anchors.index(_KNUCKLE)
    except ValueError:
        raise ValueError(
            f"convention: {convention.name!r} has no wrist or middle-finger MCP landmark, which forearm_cut needs"
        ) from None


def _joint_behind_landmark(convention: KeypointConvention, skeleton: Skeleton, wrist: int, knuckle: int) -> float:
    """How far the model's wrist joint lies behind the wrist landmark, toward the forearm, along
    the wrist-to-knuckle landmark segment (in its lengths), at rest."""
    lm = np.asarray(convention.rest_landmarks(skeleton), np.float64)
    joint = np.asarray(rest_keypoint_frames(skeleton)[1], np.float64)[_WRIST]
    seg = lm[knuckle] - lm[wrist]
    return float((lm[wrist] - joint) @ seg / (seg @ seg))


def _to_mask_pixels(pixels: np.ndarray, camera: Camera, mask_camera: Camera) -> np.ndarray:
    """Pixels of `camera` moved to `mask_camera`'s image along the same rays (the two share
    the pose, as `Camera.crop` gives)."""
    f0, c0 = np.asarray(camera.intrinsics[..., :2], np.float64), np.asarray(camera.intrinsics[..., 2:], np.float64)
    f1, c1 = np.asarray(mask_camera.intrinsics[..., :2], np.float64), np.asarray(mask_camera.intrinsics[..., 2:], np.float64)
    if not np.allclose(np.asarray(camera.world_to_camera), np.asarray(mask_camera.world_to_camera)):
        raise ValueError("mask_camera: expected the landmarks' camera cropped or rescaled (the same pose), e.g. Camera.crop")
    return (pixels - c0[..., None, :]) / f0[..., None, :] * f1[..., None, :] + c1[..., None, :]


def forearm_cut(
    pixels,
    camera: Camera,
    mask_camera: Camera | None = None,
    *,
    convention: str | KeypointConvention = "mediapipe21",
    margin: float = 0.0,
    skeleton: Skeleton | None = None,
) -> np.ndarray:
    """The pixels of each view's mask on the fingers' side of the wrist (for `SilhouetteObs.valid`).

    The wrist's line crosses the segment from the wrist landmark to the middle finger's MCP
    landmark at right angles, where the model's wrist joint lies along it (a detector's wrist
    landmark sits on the skin: MediaPipe's about a quarter of the segment nearer the fingers,
    by the convention's calibrated offsets), moved `margin` times the segment's length toward the
    forearm (negative: toward the fingers). Pixels past it, on the forearm's side, are False.
    Past the wrist joint the mesh has only a short stub of the forearm, so the hand's outline is
    all the fit then compares. On the calibration split of ``benchmarks/real_observations.py``
    (24 frames, MediaPipe's landmarks, 128 px masks; root / angle errors in deg), a mask with a
    forearm gives 11.15 / 9.13 uncut and, cut with `margin` -0.15, 0, 0.15, 0.3: 4.54 / 6.33,
    4.94 / 6.48, 6.65 / 7.35, 8.44 / 8.29 (a line further down lets the arm back in); the
    render's own mask, no forearm, 3.94 / 6.04 uncut, 4.74 / 6.23, 4.46 / 6.27, 4.35 / 5.93,
    4.11 / 6.09 cut (the stub's outline carries a little of the root). 0, the model's own wrist,
    is the default.

    **Arguments:**

    - `pixels`: (C, L, 2) or (L, 2) landmarks [px of `camera`'s image], NaN where unseen.
    - `camera`: the landmarks' Camera (batched over the C views, or one).
    - `mask_camera`: the masks' camera(s) when they differ from `camera` (a crop about the hand:
      `Camera.crop`; the same pose); default `camera`.
    - `convention`: the landmarks' keypoint convention (its wrist and middle-MCP landmarks).
    - `margin`: the line's shift, in units of the wrist-to-knuckle segment.
    - `skeleton`: the hand whose wrist joint the line marks (default `default_skeleton()`).

    **Returns:** (C, H, W) bool, H x W the masks' image size. A view whose wrist or middle-MCP
    landmark is unseen, or whose segment is shorter than `MIN_AXIS` of the landmarks' extent,
    keeps every pixel.
    """
    conv = keypoint_convention(convention)
    try:
        px = np.asarray(pixels, np.float64)
    except (TypeError, ValueError):  # strings, ragged lists
        raise ValueError(f"pixels: expected (C, {len(conv)}, 2) landmarks of {conv.name!r} [px] (numbers)") from None
    if px.ndim == 2:
        px = px[None]
    if px.ndim != 3 or px.shape[1:] != (len(conv), 2):
        raise ValueError(f"pixels: expected (C, {len(conv)}, 2) landmarks of {conv.name!r}, got {np.shape(pixels)}")
    if not isinstance(camera, Camera):
        raise ValueError(f"camera: expected a jaxhand Camera, got {type(camera).__name__}")
    mask_camera = camera if mask_camera is None else mask_camera
    if not isinstance(mask_camera, Camera):
        raise ValueError(f"mask_camera: expected a jaxhand Camera, got {type(mask_camera).__name__}")
    views = px.shape[0]
    for name, cam in (("camera", camera), ("mask_camera", mask_camera)):
        if cam.batch_shape not in ((), (views,)):
            raise ValueError(f"{name}: expected one camera or one per view ({views}), got batch shape {cam.batch_shape}")
    if not (is_real_number(margin) and math.isfinite(margin)):
        raise ValueError(f"margin: expected a finite number (wrist-to-knuckle lengths), got {margin!r}")
    if skeleton is not None and not isinstance(skeleton, Skeleton):
        raise ValueError(f"skeleton: expected a jaxhand Skeleton or None, got {type(skeleton).__name__}")
    px = _to_mask_pixels(px, camera, mask_camera)
    wrist, knuckle = _axis_landmarks(conv)
    shift = margin + _joint_behind_landmark(conv, default_skeleton() if skeleton is None else skeleton, wrist, knuckle)
    h, w = mask_camera.height, mask_camera.width
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    out = np.ones((views, h, w), bool)
    for k in range(views):
        a, b = px[k, wrist], px[k, knuckle]
        seen = px[k][np.all(np.isfinite(px[k]), axis=-1)]
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))) or len(seen) < 2:
            continue
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < MIN_AXIS * float(np.max(np.ptp(seen, axis=0))):
            continue
        axis /= length
        out[k] = (u - a[0]) * axis[0] + (v - a[1]) * axis[1] >= -shift * length
    return out


def forearm_mesh(hand: Hand, root=None, *, length: float = 0.25, taper: float = 1.15, segments: int = 32):
    """A forearm for synthetic masks: an elliptic cone joined to `hand`'s wrist.

    It starts inside the mesh's wrist (at the wrist joint, where the palm's cross-section is
    measured: as wide across the palm and as thick through it) and runs `length` [m] along the
    palm's long axis away from the fingers, widening by `taper` toward the elbow. The palm's
    axes do not depend on the angles (the root is the wrist's frame), so neither does the cone.

    **Returns:** ``(vertices (V, 3) [m], faces (F, 3) int32)`` in the world frame of `root`
    ((4, 4), default identity), faces wound outward like the hand's.
    """
    if not isinstance(hand, Hand):
        raise ValueError(f"hand: expected a jaxhand Hand, got {type(hand).__name__}")
    number = is_real_number
    if not (number(length) and number(taper) and math.isfinite(length) and length > 0 and math.isfinite(taper) and taper > 0):
        raise ValueError(f"length, taper: expected positive numbers, got {length!r}, {taper!r}")
    if not is_integer(segments) or segments < 3:
        raise ValueError(f"segments: expected an integer >= 3, got {segments!r}")
    import jax.numpy as jnp

    if root is not None:
        check_trailing_shape("root", root, (4, 4))
        if np.ndim(root) != 2:
            raise ValueError(f"root: expected one (4, 4) transform, got shape {np.shape(root)}")
        check_rigid("root", root)  # a NaN root gave a NaN mesh, a scaled one a scaled forearm
    root = np.eye(4) if root is None else np.asarray(root, np.float64)
    kp = np.asarray(hand.kinematics(jnp.zeros(25), jnp.eye(4)).keypoints, np.float64)
    rest = np.asarray(hand.posed_vertices(jnp.zeros(25), jnp.eye(4)), np.float64)
    down = kp[_WRIST] - kp[_KNUCKLE]
    down /= np.linalg.norm(down)
    across = kp[_INDEX] - kp[_LITTLE]
    across -= (across @ down) * down
    across /= np.linalg.norm(across)
    through = np.cross(down, across)
    # the mesh's cross-section near the wrist joint: half-width and half-thickness
    near = rest[np.abs((rest - kp[_WRIST]) @ down) < 0.01]
    rel = near - kp[_WRIST]
    a = 0.5 * float(np.ptp(rel @ across))
    b = 0.5 * float(np.ptp(rel @ through))
    centre = kp[_WRIST] + across * float(np.mean([np.min(rel @ across), np.max(rel @ across)]))
    centre = centre + through * float(np.mean([np.min(rel @ through), np.max(rel @ through)]))
    t = 2 * np.pi * np.arange(int(segments)) / int(segments)
    rings = []
    for along, grow in ((0.0, 1.0), (length, taper)):
        rings.append(centre + along * down + grow * (a * np.cos(t)[:, None] * across + b * np.sin(t)[:, None] * through))
    n = int(segments)
    verts = np.concatenate([rings[0], rings[1], [centre], [centre + length * down]])
    i = np.arange(n)
    j = (i + 1) % n
    sides = np.concatenate([np.stack([i, j, n + i], 1), np.stack([j, n + j, n + i], 1)])
    caps = np.concatenate([np.stack([np.full(n, 2 * n), j, i], 1), np.stack([np.full(n, 2 * n + 1), n + i, n + j], 1)])
    faces = np.concatenate([sides, caps]).astype(np.int32)
    # wind outward: the side faces' normals point away from the axis
    tri = verts[faces[:n]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = tri.mean(1) - centre
    out -= np.outer(out @ down, down)
    if np.mean(np.sum(normal * out, axis=1)) < 0:
        faces = faces[:, ::-1].copy()
    world = verts @ root[:3, :3].T + root[:3, 3]
    return world, faces
