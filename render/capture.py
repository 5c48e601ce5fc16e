"""Rendered marker motion capture (paper §2.4): a recording of a subject `Hand`, made the way the
paper filmed its subjects, for `jaxhand.fitting.mocap` to measure.

No recording ships, so `capture_session` makes one from a subject `Hand` (its `Dynamics` is the
ground truth):

1. **Motion.** `jaxhand.fitting.flexion_cycles`: for each finger, cycles of 10 to 30 frames,
   natural postures of the subject's model under ramped direct inputs with scatter.
2. **Markers.** One coloured marker per joint of the recorded finger and one on its tip
   (`jaxhand.fitting.mocap.MARKERS`). A marker is a small sphere stuck on the skin *where the
   line from the joint centre to the camera leaves the finger* (found by ray casting the posed
   mesh of that finger), so it projects exactly onto the joint centre and the rasterizer's
   depth test hides it wherever another finger (or the palm) is in front: occlusion is real,
   not simulated. Only the recorded finger wears markers in its session (five saturated hues,
   `MARKER_COLORS`, are enough and cannot be confused with another finger's markers).
3. **Camera.** One calibrated pinhole camera per finger session
   (`jaxhand.fitting.mocap.finger_camera`).
4. **Image formation.** `jaxhand.render.Renderer` (shaded skin, markers unlit), a Gaussian blur
   (``scipy.ndimage.gaussian_filter``, `blur_px`) and Gaussian sensor noise (`noise`), uint8.

`capture_and_estimate` runs the paper's whole §2.4 chain: record, detect, measure, fit the
joint-pair lines (`jaxhand.fitting.estimate_coupling`).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from jaxhand._numbers import is_integer, is_real_number
from jaxhand.dynamics import Dynamics
from jaxhand.fitting.coupling import estimate_coupling
from jaxhand.fitting.mocap import MARKER_COLORS, MARKERS, check_finger, finger_camera, marker_positions, session_angles
from jaxhand.fitting.synthetic import flexion_cycles
from jaxhand.hand import Hand
from jaxhand.skeleton import FINGERS, JOINT_NAMES

from .rasterizer import Renderer

__all__ = ["CaptureSession", "capture_session", "capture_and_estimate"]

_BACKGROUND = (0.18, 0.20, 0.24)


class CaptureSession(eqx.Module):
    """A rendered motion-capture recording (one finger at a time, one camera per finger).

    **Fields** (N frames, M = 5 marker slots; the thumb's fifth slot is unused, NaN):

    - `frames`: (N, H, W, 3) uint8 images (blurred, noisy).
    - `cameras`: tuple of `jaxhand.Camera`, one per recorded finger (static order `fingers`).
    - `fingers`: static tuple of the recorded fingers' letters, in session order.
    - `finger`: (N,) index into `fingers` of the finger recorded in each frame.
    - `tau_hat`: (N, 25) the direct inputs [N·m] of each frame.
    - `theta_true`: (N, 25) the true joint angles [rad] (the subject's natural postures).
    - `markers_world`: (N, M, 3) true marker centres on the skin [m], world frame.
    - `markers_uv`: (N, M, 2) their true pixel positions [px] (= the joint centres' projections).
    - `visible`: (N, M) bool, True where at least `min_area` pixels of a marker were drawn
      (the depth test hides the others).
    - `marker_diameter`: static, the markers' diameter [m].
    """

    frames: np.ndarray
    cameras: tuple
    finger: Int[Array, " N"]
    tau_hat: Float[Array, "N 25"]
    theta_true: Float[Array, "N 25"]
    markers_world: Float[Array, "N M 3"]
    markers_uv: Float[Array, "N M 2"]
    visible: Bool[Array, "N M"]
    fingers: tuple[str, ...] = eqx.field(static=True)
    marker_diameter: float = eqx.field(static=True, default=0.006)

    @property
    def n_frames(self) -> int:
        return int(self.frames.shape[0])

    def frames_of(self, finger: str) -> np.ndarray:
        """Indices of the frames that record `finger`."""
        check_finger(finger)
        if finger not in self.fingers:
            raise ValueError(f"finger {finger!r} was not recorded in this session (fingers {self.fingers})")
        return np.flatnonzero(np.asarray(self.finger) == self.fingers.index(finger))

    def camera_of(self, finger: str):
        """The camera of `finger`'s frames."""
        self.frames_of(finger)
        return self.cameras[self.fingers.index(finger)]


def _skin_markers(vertices: np.ndarray, faces: np.ndarray, centres: np.ndarray, eye: np.ndarray, lift: float) -> np.ndarray:
    """Where the segment from each centre to the camera leaves the given (finger) faces, lifted
    by `lift` toward the camera; the centre itself if the ray meets none of them."""
    import trimesh

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    dirs = eye - centres
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    locations, ray_idx, _ = mesh.ray.intersects_location(centres, dirs, multiple_hits=True)
    out = centres.copy()
    for k in range(len(centres)):
        hits = locations[ray_idx == k]
        if len(hits):
            d = (hits - centres[k]) @ dirs[k]
            far = float(d.max())  # the last exit from the finger toward the camera
            out[k] = centres[k] + (far + lift) * dirs[k]
    return out


def _project_np(camera, points: np.ndarray) -> np.ndarray:
    """`jaxhand.camera.project` in NumPy (points in front of the camera): (..., 2) [px]."""
    w2c = np.asarray(camera.world_to_camera, float)
    fx, fy, cx, cy = np.asarray(camera.intrinsics, float)
    p = points @ w2c[:3, :3].T + w2c[:3, 3]
    return np.stack([fx * p[..., 0] / p[..., 2] + cx, fy * p[..., 1] / p[..., 2] + cy], axis=-1)


def _finger_faces(hand: Hand, finger: str) -> np.ndarray:
    """Faces whose vertices are mostly skinned to the finger's joint frames."""
    w = np.asarray(hand.surface.weights)
    joints = [JOINT_NAMES.index(f"{finger}{j}") for j in range(1, 5) if f"{finger}{j}" in JOINT_NAMES]
    own = w[:, joints].sum(axis=1) > 0.5
    f = np.asarray(hand.faces)
    return f[own[f].sum(axis=1) >= 2]


def capture_session(
    subject: Hand,
    key: PRNGKeyArray,
    *,
    fingers: Sequence[str] = FINGERS,
    n_cycles: int = 2,
    frames_per_cycle: int | tuple[int, int] = (10, 30),
    width: int = 256,
    height: int = 256,
    marker_diameter: float = 0.006,
    blur_px: float = 0.7,
    noise: float = 3.0,
    scatter: float = 0.15,
    amplitude: float = 1.0,
    tilt: dict[str, float] | None = None,
    min_area: int = 4,
) -> CaptureSession:
    """Record flex/extension cycles of each finger as the paper did, rendered.

    **Arguments:**

    - `subject`: the `Hand` filmed; its `dynamics` is the ground truth of the motion.
    - `key`: a `jax.random` key (motion and image noise).
    - `fingers`: the fingers recorded, in order.
    - `n_cycles`, `frames_per_cycle`: cycles per finger and frames per cycle (10 to 30, or a
      range), as `flexion_cycles`.
    - `width`, `height`: image size [px].
    - `marker_diameter`: [m] of the marker spheres.
    - `blur_px`: standard deviation of the Gaussian blur [px] (0: none).
    - `noise`: standard deviation of the Gaussian image noise [grey levels of 255].
    - `scatter`, `amplitude`: motion scatter and typical peak flexion [rad] (`flexion_cycles`).
    - `tilt`: optional ``{finger: tilt [rad]}`` overriding the view tilts (`finger_camera`).
    - `min_area`: drawn pixels above which a marker counts as visible in `CaptureSession.visible`.

    **Returns:** a `CaptureSession`.
    """
    from scipy.ndimage import gaussian_filter

    if not isinstance(subject, Hand):
        raise ValueError(f"subject: expected a jaxhand Hand, got {type(subject).__name__}")
    fingers = tuple(fingers)
    if not fingers:
        raise ValueError("fingers: expected at least one finger")
    for f in fingers:
        check_finger(f, "fingers")
    if len(set(fingers)) != len(fingers):
        raise ValueError(f"fingers: each finger at most once, got {fingers}")
    if not (marker_diameter > 0 and np.isfinite(marker_diameter)):
        raise ValueError(f"marker_diameter: expected a positive size [m], got {marker_diameter}")
    if not (blur_px >= 0 and noise >= 0 and np.isfinite(blur_px) and np.isfinite(noise)):  # NaN noise: black frames
        raise ValueError(f"blur_px and noise must be non-negative, finite numbers, got {blur_px} and {noise}")
    if not is_integer(min_area) or min_area < 1:
        # min_area = 0 counted every marker visible, hidden ones included
        raise ValueError(f"min_area: expected a count of pixels >= 1, got {min_area!r}")
    if tilt is not None and not isinstance(tilt, dict):
        raise ValueError(f"tilt: expected a dict {{finger: tilt [rad]}}, got {type(tilt).__name__}")
    for f, angle in (tilt or {}).items():
        check_finger(f, "tilt")  # a key such as 'i' or 'index' was ignored silently
        if not is_real_number(angle) or not np.isfinite(angle):
            raise ValueError(f"tilt: the tilt of finger {f!r} must be a finite number [rad], got {angle!r}")
    k_motion, k_noise = jax.random.split(key)
    motion = flexion_cycles(
        subject.dynamics, n_cycles, frames_per_cycle, k_motion, fingers=fingers, scatter=scatter, amplitude=amplitude, noise_deg=0.0
    )
    theta = np.asarray(motion.theta_true)
    finger_letter = np.asarray(FINGERS)[np.asarray(motion.finger)]
    finger_idx = np.array([fingers.index(f) for f in finger_letter])
    n = theta.shape[0]
    tilt = tilt or {}
    cams = tuple(finger_camera(subject.skeleton, f, width=width, height=height, tilt=tilt.get(f)) for f in fingers)
    verts = np.asarray(subject.posed_vertices(jnp.asarray(theta)))
    kin = subject.kinematics(jnp.asarray(theta))
    positions, tips = np.asarray(kin.positions), np.asarray(kin.tips)
    faces = np.asarray(subject.faces)
    own_faces = {f: _finger_faces(subject, f) for f in fingers}
    m_max = max(len(v) for v in MARKERS.values())
    markers_world = np.full((n, m_max, 3), np.nan)
    markers_uv = np.full((n, m_max, 2), np.nan)
    visible = np.zeros((n, m_max), bool)
    frames = np.empty((n, height, width, 3), np.uint8)
    rng = np.random.default_rng(np.asarray(jax.random.randint(k_noise, (), 0, 2**31 - 1)).item())
    with Renderer(width, height, background=_BACKGROUND) as renderer:
        for i in range(n):
            f = finger_letter[i]
            cam = cams[finger_idx[i]]
            eye = np.asarray(cam.position, float)
            centres = marker_positions(positions[i], tips[i], f)
            m = len(centres)
            world = _skin_markers(verts[i], own_faces[f], centres, eye, 0.3 * marker_diameter)
            markers_world[i, :m] = world
            markers_uv[i, :m] = _project_np(cam, centres)
            colors = MARKER_COLORS[:m]
            res = renderer.render(
                verts[i], faces, cam, outputs=("rgb",), joints=world, joint_colors=colors,
                marker_size=marker_diameter, marker_units="m", overlay_on_top=False,
            )
            clean = np.asarray(res.rgb)
            for k in range(m):
                visible[i, k] = int(np.all(clean == colors[k], axis=-1).sum()) >= min_area
            img = clean.astype(np.float32)
            if blur_px > 0:
                img = gaussian_filter(img, sigma=(blur_px, blur_px, 0))
            if noise > 0:
                img = img + rng.normal(0.0, noise, img.shape).astype(np.float32)
            frames[i] = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    dtype = subject.dynamics.stiffness.dtype
    return CaptureSession(
        frames=frames,
        cameras=cams,
        finger=jnp.asarray(finger_idx),
        tau_hat=jnp.asarray(motion.tau_hat, dtype),
        theta_true=jnp.asarray(theta, dtype),
        markers_world=jnp.asarray(markers_world, dtype),
        markers_uv=jnp.asarray(markers_uv, dtype),
        visible=jnp.asarray(visible),
        fingers=fingers,
        marker_diameter=float(marker_diameter),
    )


def capture_and_estimate(
    subject: Hand,
    pairs: Sequence[tuple[str, str]] | Dynamics,
    *,
    key: PRNGKeyArray,
    weighting: str = "paper",
    method: str = "auto",
    through_origin: bool = False,
    session_kwargs: dict | None = None,
    detect_kwargs: dict | None = None,
    return_session: bool = False,
):
    """The paper's §2.4 pipeline: record (render), detect markers, measure angles, fit lines.

    **Arguments:**

    - `subject`: the filmed `Hand` (ground-truth `Dynamics`).
    - `pairs`: related joint pairs for `estimate_coupling`; both DOF of a pair must be
      observed in the same frames (`OBSERVED_DOF` of one recorded finger).
    - `key`: a `jax.random` key.
    - `weighting`, `through_origin`: passed to `estimate_coupling`.
    - `method`: angle method of `angles_from_markers`.
    - `session_kwargs`: passed to `capture_session` (fingers, cycles, image size, noise, ...).
    - `detect_kwargs`: passed to `detect_markers`.
    - `return_session`: also return the `CaptureSession`.

    **Returns:** ``(angles, coupling)``: (N, 25) measured angles [rad] (NaN where not measured)
    and the `CouplingEstimate`; ``(angles, coupling, session)`` with `return_session`.
    """
    session_kwargs = dict(session_kwargs or {})
    session = capture_session(subject, key, **session_kwargs)
    angles, mask = session_angles(session, subject.skeleton, method=method, **(detect_kwargs or {}))
    coupling = estimate_coupling(jnp.asarray(angles), pairs, weighting, jnp.asarray(mask), through_origin=through_origin)
    if return_session:
        return angles, coupling, session
    return angles, coupling
