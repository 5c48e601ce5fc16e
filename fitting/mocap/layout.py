"""The markers and cameras of a capture: which markers each finger wears (and their colours),
which angles they observe, the finger's flexion plane, and the calibrated camera of each
finger's session (pure geometry, no rendering)."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from jaxhand.kinematics import forward_kinematics
from jaxhand.skeleton import DOF_NAMES, FINGERS, JOINT_NAMES, N_DOF, TIP_NAMES, TIP_PARENTS, Skeleton

__all__ = [
    "MARKERS",
    "TIP_MARKER_AT",
    "MARKER_COLORS",
    "OBSERVED_DOF",
    "check_finger",
    "finger_dofs",
    "marker_positions",
    "tip_markers",
    "flexion_plane",
    "finger_camera",
    "expected_marker_area",
]

MARKERS: dict[str, tuple[str, ...]] = {
    "T": ("T1", "T2", "T3", "T_tip"),
    **{f: (f"{f}1", f"{f}2", f"{f}3", f"{f}4", f"{f}_tip") for f in "IMRL"},
}
"""The markers of each finger, in order along the finger (joints, then the tip)."""

TIP_MARKER_AT = 0.5
"""Where the tip marker sits along the last bone: this fraction of the way from the last joint
to the fingertip (see `marker_positions`)."""

MARKER_COLORS = np.array([(255, 255, 0), (0, 255, 0), (0, 0, 255), (255, 0, 255), (0, 255, 255)], np.uint8)
"""Colours (uint8 RGB) of the markers along a finger: yellow (CMC), green (MCP), blue (PIP /
thumb IP), magenta (DIP / thumb tip), cyan (tip). Hues 60, 120, 240, 300, 180 degrees: 60
degrees apart, far from the skin's (about 20 degrees, and unsaturated), so blur and shading
cannot turn one into another. Yellow, whose blur fringe with the skin keeps a yellow hue
longest (a centroid bias of about 0.2 px against 0.07 px for the others), marks the CMC, whose
segment (the metacarpal) is the longest."""

OBSERVED_DOF: dict[str, tuple[str, ...]] = {
    "T": ("T2x", "T3x"),
    **{f: (f"{f}2x", f"{f}3x", f"{f}4x") for f in "IMRL"},
}
"""The flexion DOF measured at the interior markers of each finger (one per interior marker)."""

# Side of the flexion axis (the MCP's x axis at rest) the camera sits on, and the default tilt
# of the view about the finger's long axis toward the back of the hand [rad]. See the
# `jaxhand.fitting.mocap` docstring.
_VIEW_SIDE = {"T": +1.0, "I": +1.0, "M": +1.0, "R": -1.0, "L": -1.0}
_VIEW_TILT = {"T": 0.0, "I": 0.0, "M": math.radians(40.0), "R": math.radians(40.0), "L": 0.0}


def check_finger(finger: str, name: str = "finger") -> str:
    """`finger` if it is one of ``T I M R L``; else `ValueError` naming the argument `name`."""
    if not isinstance(finger, str) or finger not in FINGERS:
        raise ValueError(f"{name}: unknown finger {finger!r}; expected one of {FINGERS}")
    return finger


def finger_dofs(finger: str) -> np.ndarray:
    """Indices of all DOF of a finger's joints (e.g. I1x I2x I2z I3x I4x)."""
    check_finger(finger)
    return np.array([i for i, n in enumerate(DOF_NAMES) if n[0] == finger], int)


def marker_positions(positions, tips, finger: str) -> np.ndarray:
    """World positions (..., n_markers, 3) [m] of a finger's joint centres and its tip marker
    (`MARKERS`) from `Kinematics.positions` (..., 20, 3) and `Kinematics.tips` (..., 5, 3).

    The tip marker sits over the middle of the last bone (`TIP_MARKER_AT` of the way from the
    last joint to the fingertip), as a marker stuck on a fingertip does: the fingertip keypoint
    itself is the finger's end on the skin, where a marker would hang off the finger."""
    idx = [JOINT_NAMES.index(n) for n in MARKERS[check_finger(finger)][:-1]]
    tip = TIP_NAMES.index(MARKERS[finger][-1])
    positions, tips = np.asarray(positions), np.asarray(tips)
    return np.concatenate([positions[..., idx, :], tip_markers(positions, tips)[..., tip : tip + 1, :]], axis=-2)


def tip_markers(positions, tips):
    """The five tip markers (..., 5, 3) [m]: `TIP_MARKER_AT` of the way from each finger's last
    joint to its fingertip (NumPy or JAX arrays, as given)."""
    last = positions[..., np.asarray(TIP_PARENTS), :]
    return last + TIP_MARKER_AT * (tips - last)


def flexion_plane(skeleton: Skeleton, finger: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The finger's flexion plane at rest: ``(point, normal, e1, e2)``, each (3,), world frame:
    the MCP (thumb: MCP) joint's origin, its x axis (the flexion axis, the plane's normal), its
    y axis (along the bone) and ``e2 = normal x e1`` (toward the palm)."""
    fk = forward_kinematics(skeleton, jnp.zeros(N_DOF, skeleton.offsets.dtype))
    t = np.asarray(fk.transforms[JOINT_NAMES.index(f"{check_finger(finger)}2")], float)
    point, normal, e1 = t[:3, 3], t[:3, 0], t[:3, 1]
    return point, normal, e1, np.cross(normal, e1)


def finger_camera(
    skeleton: Skeleton,
    finger: str,
    *,
    width: int = 256,
    height: int = 256,
    distance: float = 1.5,
    tilt: float | None = None,
    field: float = 0.2,
):
    """The calibrated camera of one finger's session (see the `jaxhand.fitting.mocap` docstring).

    It looks along the finger's flexion axis (the MCP's x axis at rest), from the side in
    `_VIEW_SIDE`, rotated by `tilt` about the finger's long axis toward the back of the hand,
    at the middle of the finger's range of motion; the finger's long axis points up in the image.

    **Arguments:**

    - `skeleton`: the subject's `Skeleton`.
    - `finger`: ``"T"``, ``"I"``, ``"M"``, ``"R"`` or ``"L"``.
    - `width`, `height`: image size [px].
    - `distance`: camera to target [m]. Far (a telephoto view): with perspective, a finger that
      abducts out of its plane shifts its markers in the image by its offset times the ray's
      slope, which the plane methods cannot tell from flexion.
    - `tilt`: [rad]; default 0 for T, I, L and 40 degrees for M, R (their neighbours hide them
      from the side).
    - `field`: the extent [m] the shorter image side covers at the target.

    **Returns:** a `jaxhand.Camera`.
    """
    from jaxhand.camera import look_at

    check_finger(finger)
    point, normal, e1, e2 = flexion_plane(skeleton, finger)
    tilt = _VIEW_TILT[finger] if tilt is None else float(tilt)
    # The target: the middle of the region the finger sweeps when it flexes (toward the palm).
    fk = forward_kinematics(skeleton, jnp.zeros(N_DOF, skeleton.offsets.dtype))
    rest = marker_positions(fk.positions, fk.tips, finger)
    length = float(np.linalg.norm(rest[-1] - point))
    target = point + 0.35 * length * e1 + 0.3 * length * e2
    dorsal = -e2
    side = _VIEW_SIDE[finger]
    direction = side * math.cos(tilt) * normal + math.sin(tilt) * dorsal
    eye = target + distance * direction
    focal = min(width, height) * distance / field
    return look_at(eye, target, up=-e1, width=width, height=height, focal=focal, near=0.05, far=distance + 1.0)


def expected_marker_area(camera, skeleton: Skeleton, finger: str, marker_diameter: float) -> float:
    """Image area [px] of a fully visible marker of `finger`: ``π/4 (f d / z)²`` with z the
    depth of the finger's MCP at rest (the calibration)."""
    if not (math.isfinite(marker_diameter) and marker_diameter > 0):  # a negative one gave the area of its opposite
        raise ValueError(f"marker_diameter: expected a positive size [m], got {marker_diameter}")
    point, _, _, _ = flexion_plane(skeleton, finger)
    w2c = np.asarray(camera.world_to_camera, float)
    z = float(w2c[2, :3] @ point + w2c[2, 3])
    if not z > 0:  # a ZeroDivisionError at 0, an area for a finger behind the camera below
        raise ValueError(f"camera: the finger's MCP lies at depth {z:.3g} m, not in front of the camera")
    f = float(np.sqrt(np.prod(np.asarray(camera.intrinsics, float)[:2])))
    return math.pi / 4 * (f * marker_diameter / z) ** 2
