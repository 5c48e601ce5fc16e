"""The hand skeleton: rigid links, joints and their degrees of freedom (the paper's Fig. 1).

Topology is static NumPy/Python data; geometry (offsets, rest orientations, tip offsets) is
array leaves, so `jax.grad` reaches the bone lengths and rest frames too.

**Joints.** Twenty joint frames: the wrist ``W`` (the root; its link is the palm), the thumb's
``T1, T2, T3`` (CMC, MCP, IP) and ``I1..I4``, ``M1..M4``, ``R1..R4``, ``L1..L4`` (CMC, MCP, PIP,
DIP) of the index, middle, ring and little fingers. Each finger ends in a tip
(``T_tip .. L_tip``), carried by its last joint: the end of the finger on the skin, where hand
trackers and keypoint data sets put their fingertips (`fingertips_on_skin`). Link ``j`` is the bone from joint ``j`` to its
child (or tip), rigidly attached to joint frame ``j``.

**Degrees of freedom.** Joint 1 of the thumb and joint 2 of every finger (the thumb included,
as in the paper's "joint(2) of all fingers") have two DOF, flexion about local x and abduction
about local z; every other joint has flexion only: 25 DOF, ordered by finger (T, I, M, R, L),
then joint, then axis (x before z)::

    T1x T1z T2x T2z T3x  I1x I2x I2z I3x I4x  M1x M2x M2z M3x M4x
    R1x R2x R2z R3x R4x  L1x L2x L2z L3x L4x

**Joint frames** follow the paper's convention: local +y runs along the bone toward the
fingertip, local +z points out of the palm (palmar), x = y × z. Positive flexion (about +x)
curls the finger toward the palm. Positive abduction (about +z) swings the finger toward the
little-finger (ulnar) side of a right hand; a mirrored (left) skeleton flips the abduction
axis so that an angle keeps its anatomical meaning on both hands. A two-DOF joint rotates as
``R = Rz(abduction) @ Rx(flexion)``: the finger first swings in the palm plane, then flexes in
its own plane.

**The default hand** comes from the WebXR generic hand (``jaxhand/data/right.glb``, MIT): its
joints, and its fingertips moved from the file's tip nodes (about 1 cm inside the finger) along
their bones to the skin. A WebXR
joint's local −z points along the bone and its local +y out of the back of the hand, so our axes
are ``x = −x_webxr``, ``y = −z_webxr``, ``z = −y_webxr``: WebXR's negative "curl" about x is our
positive flexion, and its abduction about y is ours about z.
"""

from __future__ import annotations

from functools import cache
from importlib import resources
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from . import compilation_cache  # noqa: F401  (jaxhand's first JAX module turns the persistent cache on)
from .compilation_cache import on_device
from .gltf import WEBXR_JOINT_NAMES, webxr_joint_frames

FINGERS: tuple[str, ...] = ("T", "I", "M", "R", "L")
FINGER_NAMES: dict[str, str] = {"T": "thumb", "I": "index", "M": "middle", "R": "ring", "L": "little"}
_N_FINGER_JOINTS = {"T": 3, "I": 4, "M": 4, "R": 4, "L": 4}
_TWO_DOF_JOINT = {"T": (1, 2), "I": (2,), "M": (2,), "R": (2,), "L": (2,)}


def _build_topology():
    names, parents = ["W"], [-1]
    tip_parents = []
    for finger in FINGERS:
        for j in range(1, _N_FINGER_JOINTS[finger] + 1):
            parents.append(0 if j == 1 else len(names) - 1)
            names.append(f"{finger}{j}")
        tip_parents.append(len(names) - 1)
    dof_names, dof_joint, dof_axis = [], [], []
    for finger in FINGERS:
        for j in range(1, _N_FINGER_JOINTS[finger] + 1):
            axes = ("x", "z") if j in _TWO_DOF_JOINT[finger] else ("x",)
            for axis in axes:
                dof_names.append(f"{finger}{j}{axis}")
                dof_joint.append(names.index(f"{finger}{j}"))
                dof_axis.append(axis)
    return names, parents, tip_parents, dof_names, dof_joint, dof_axis


_names, _parents, _tip_parents, _dof_names, _dof_joint, _dof_axis = _build_topology()

JOINT_NAMES: tuple[str, ...] = tuple(_names)
"""The 20 joint frames, the wrist first."""
PARENTS: tuple[int, ...] = tuple(_parents)
"""Parent joint index of each joint (−1 for the wrist)."""
TIP_NAMES: tuple[str, ...] = tuple(f"{f}_tip" for f in FINGERS)
TIP_PARENTS: tuple[int, ...] = tuple(_tip_parents)
"""Index of the joint that carries each fingertip (T3, I4, M4, R4, L4)."""
DOF_NAMES: tuple[str, ...] = tuple(_dof_names)
"""The 25 degrees of freedom, in the order of every ``theta`` vector."""
DOF_JOINT: tuple[int, ...] = tuple(_dof_joint)
DOF_AXIS: tuple[str, ...] = tuple(_dof_axis)
N_JOINTS = len(JOINT_NAMES)
N_DOF = len(DOF_NAMES)
N_TIPS = len(TIP_NAMES)
N_KEYPOINTS = N_JOINTS + N_TIPS
BONE_NAMES: tuple[str, ...] = tuple(JOINT_NAMES[1:]) + TIP_NAMES
"""The 24 bones of `Skeleton.with_bone_scales`, each named by the joint (or tip) it ends at."""
N_BONES = len(BONE_NAMES)

KEYPOINT_NAMES: tuple[str, ...] = ("W",) + tuple(
    name for f in FINGERS for name in [f"{f}{j}" for j in range(1, _N_FINGER_JOINTS[f] + 1)] + [f"{f}_tip"]
)
"""Our names of the 25 keypoints (joints and tips), in WebXR order."""

_keypoint_source = [("joint", JOINT_NAMES.index(n)) if not n.endswith("_tip") else ("tip", TIP_NAMES.index(n)) for n in KEYPOINT_NAMES]
KEYPOINT_JOINT_INDEX: tuple[int, ...] = tuple(i for kind, i in _keypoint_source if kind == "joint")
KEYPOINT_TIP_INDEX: tuple[int, ...] = tuple(i for kind, i in _keypoint_source if kind == "tip")


def _keypoint_parent(kind: str, i: int) -> int:
    parent = PARENTS[i] if kind == "joint" else TIP_PARENTS[i]  # a joint index, -1 for the wrist
    return -1 if parent < 0 else KEYPOINT_NAMES.index(JOINT_NAMES[parent])


KEYPOINT_PARENTS: tuple[int, ...] = tuple(_keypoint_parent(kind, i) for kind, i in _keypoint_source)
"""Parent keypoint of each of the 25 keypoints (−1 for the wrist), from the joint tree: a
finger's first joint hangs from the wrist, every other joint from its parent joint, each tip
from the joint that carries it."""


def keypoint_bones() -> np.ndarray:
    """The hand's 24 bones as index pairs into the 25 keypoints (`KEYPOINT_NAMES` order).

    **Returns:** (24, 2) int64 ``(parent, child)`` pairs (from `KEYPOINT_PARENTS`): what a
    skeleton drawing connects, e.g. the renderer's ``bones=`` with ``joints=keypoints``.
    """
    return np.asarray([(p, i) for i, p in enumerate(KEYPOINT_PARENTS) if p >= 0], dtype=np.int64)


# Frame change from a WebXR joint frame to ours (columns: our x, y, z in WebXR axes).
WEBXR_FROM_OURS = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
_MIRROR = np.diag([-1.0, 1.0, 1.0])  # the reflection that turns a right hand into a left one


def dof_index(name_or_finger: str, joint: int | None = None, axis: str | None = None) -> int:
    """Index of one DOF in ``theta``, by name (``"M2x"``) or by (finger, joint, axis).

    **Arguments:**

    - `name_or_finger`: a DOF name from `DOF_NAMES`, or a finger letter T, I, M, R, L.
    - `joint`: the joint number (1 = CMC) when a finger is given.
    - `axis`: ``"x"`` (flexion) or ``"z"`` (abduction) when a finger is given; default ``"x"``.

    **Returns:** an int in ``[0, 25)``. Raises `ValueError` for an unknown DOF.
    """
    if joint is None:
        name = name_or_finger
    else:
        name = f"{name_or_finger}{joint}{axis or 'x'}"
    try:
        return DOF_NAMES.index(name)
    except ValueError:
        raise ValueError(f"unknown DOF name {name!r}; expected one of {', '.join(DOF_NAMES)}") from None


def dof_indices(names) -> np.ndarray:
    """Indices of several DOF names (see `dof_index`)."""
    return np.array([dof_index(n) for n in names], dtype=np.int32)


class Skeleton(eqx.Module):
    """Rigid links and joint frames of one hand.

    **Fields:**

    - `offsets`: (20, 3) origin of each joint frame in its parent's frame [m]; for the wrist,
      in the world frame.
    - `rest_rotations`: (20, 3, 3) rest orientation of each joint frame relative to its parent's
      (columns are the joint's axes in parent coordinates); for the wrist, in the world frame.
    - `tip_offsets`: (5, 3) each fingertip in the frame of the joint that carries it [m].
    - `side`: ``"right"`` or ``"left"`` (static).
    """

    offsets: Float[Array, "20 3"]
    rest_rotations: Float[Array, "20 3 3"]
    tip_offsets: Float[Array, "5 3"]
    side: Literal["right", "left"] = eqx.field(static=True, default="right")

    def __check_init__(self):
        for name, shape in (("offsets", (N_JOINTS, 3)), ("rest_rotations", (N_JOINTS, 3, 3)), ("tip_offsets", (N_TIPS, 3))):
            if tuple(jnp.shape(getattr(self, name))) != shape:
                raise ValueError(f"Skeleton.{name}: expected shape {shape}, got {tuple(jnp.shape(getattr(self, name)))}")
        if self.side not in ("right", "left"):
            raise ValueError(f"Skeleton.side: expected 'right' or 'left', got {self.side!r}")
        for name in ("offsets", "rest_rotations", "tip_offsets"):
            value = getattr(self, name)
            # Concrete arrays are checked here; traced ones by `forward_kinematics` (eqx.error_if).
            if not isinstance(value, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(value))):
                raise ValueError(f"Skeleton.{name} contains NaN or inf")

    @property
    def abduction_sign(self) -> float:
        """+1 for a right hand, −1 for a left one (see the module docstring)."""
        return 1.0 if self.side == "right" else -1.0

    def length(self) -> Array:
        """Hand length at rest [m]: wrist to middle fingertip; (*batch,) for a batch of
        skeletons (leaves with leading axes, see `with_bone_scales`)."""
        # The rest chain W, M1..M4, M_tip composed here (theta = 0 turns no joint), so that the
        # skeleton does not depend on the kinematics module (which depends on it).
        tip = FINGERS.index("M")
        chain = [TIP_PARENTS[tip]]
        while PARENTS[chain[-1]] > 0:
            chain.append(PARENTS[chain[-1]])
        rot, pos = self.rest_rotations[..., 0, :, :], self.offsets[..., 0, :]
        for j in reversed(chain):
            pos = pos + (rot @ self.offsets[..., j, :, None])[..., 0]
            rot = rot @ self.rest_rotations[..., j, :, :]
        return jnp.linalg.norm((rot @ self.tip_offsets[..., tip, :, None])[..., 0] + pos - self.offsets[..., 0, :], axis=-1)

    def scaled(self, factor: float | None = None, *, length: float | None = None) -> Skeleton:
        """The same hand scaled about its wrist, by `factor` or to a hand `length` [m]
        (wrist to middle fingertip). Angles keep their meaning. Differentiable in `factor`
        (traced, it is checked under jit, `eqx.error_if`); a batch of skeletons (see
        `with_bone_scales`) is scaled hand by hand, to one `length` each."""
        from ._checks import array_module, check_positive, is_concrete

        if (factor is None) == (length is None):
            raise ValueError("scaled: give exactly one of factor= or length=")
        if length is not None:
            if not (np.isfinite(length) and length > 0):
                raise ValueError(f"scaled: length must be positive and finite [m], got {length}")
            factor = length / self.length()
        elif not is_concrete(factor):
            factor = check_positive("scaled: factor", factor)
        elif factor is None or not (np.isfinite(factor) and factor > 0):  # None is ruled out above
            raise ValueError(f"scaled: factor must be positive and finite, got {factor}")
        xp = array_module(self.offsets, self.tip_offsets, factor)  # NumPy for concrete arrays: no eager op compiles
        f = xp.asarray(factor, self.offsets.dtype)[..., None, None]  # (*batch, 1, 1)
        rows = xp.where(np.arange(N_JOINTS)[:, None] == 0, xp.ones((), f.dtype), f)  # the wrist stays where it is
        offsets = on_device(xp.asarray(self.offsets) * rows, self.offsets.dtype)
        tips = on_device(xp.asarray(self.tip_offsets) * f, self.tip_offsets.dtype)
        return eqx.tree_at(lambda s: (s.offsets, s.tip_offsets), self, (offsets, tips))

    def with_bone_scales(self, scales: Float[ArrayLike, "*batch 24"]) -> Skeleton:
        """The same hand with each bone's length multiplied by its factor (angles keep their
        meaning, joint frames keep their orientations).

        **Arguments:**

        - `scales`: (24,) positive factors in `BONE_NAMES` order: the bone ending at each joint
          but the wrist (its offset from the parent joint, `offsets[1:]`), then each fingertip's
          bone (`tip_offsets`). Ones give this skeleton back; all equal to ``s`` is
          ``scaled(s)``. (*batch, 24) gives a batch of skeletons: every leaf then carries the
          batch (as ``jax.vmap`` over the scales would).

        **Returns:** a `Skeleton`. Differentiable in `scales`; raises `ValueError` for a wrong
        shape, and (under jit too) for factors that are not positive and finite. Concrete
        arrays are computed on the host (an eager op would compile a program per shape).
        """
        from ._checks import array_module, check_positive
        from .compilation_cache import on_device

        xp = array_module(scales, *jax.tree_util.tree_leaves(self))
        scales = xp.asarray(scales, self.offsets.dtype)
        if scales.shape[-1:] != (N_BONES,):
            raise ValueError(f"with_bone_scales: scales must have shape (*batch, {N_BONES}) (BONE_NAMES order), got {scales.shape}")
        if xp is np and not np.all(np.isfinite(scales) & (scales > 0)):
            raise ValueError("with_bone_scales: scales must be positive and finite")
        if xp is jnp:
            scales = check_positive("with_bone_scales: scales", scales)
        own = jnp.shape(self.offsets)[:-2]  # a batch of skeletons already (its leaves' leading axes)
        try:
            batch = np.broadcast_shapes(scales.shape[:-1], own)
        except ValueError:
            raise ValueError(f"with_bone_scales: scales of batch shape {scales.shape[:-1]} for a batch of {own} skeletons") from None
        grow = lambda x: xp.broadcast_to(xp.asarray(x), batch + jnp.shape(x)[len(own) :])  # noqa: E731
        skel = jax.tree_util.tree_map(grow, self) if batch != own else self
        joints = xp.concatenate([xp.ones(scales.shape[:-1] + (1,), scales.dtype), scales[..., : N_JOINTS - 1]], axis=-1)
        parts = (xp.asarray(skel.offsets) * joints[..., None], xp.asarray(skel.tip_offsets) * scales[..., N_JOINTS - 1 :, None])
        skel = eqx.tree_at(lambda s: (s.offsets, s.tip_offsets), skel, parts)
        return jax.tree_util.tree_map(on_device, skel) if xp is np else skel

    def mirrored(self) -> Skeleton:
        """The mirror-image hand (right ↔ left) reflected through the world plane x = 0.

        Frames stay right-handed (their x axis is negated after the reflection) and the
        abduction sign flips with `side`, so the same ``theta`` gives the mirror-image posture.
        A batch of skeletons (see `with_bone_scales`) is mirrored hand by hand.
        """
        batch = jnp.shape(self.offsets)[:-2]
        if batch:  # one hand at a time (a Skeleton holds one hand's shapes)
            flat = jax.tree_util.tree_map(lambda x: jnp.reshape(x, (-1,) + jnp.shape(x)[len(batch):]), self)
            out = jax.vmap(Skeleton.mirrored)(flat)
            return jax.tree_util.tree_map(lambda x: x.reshape(batch + x.shape[1:]), out)
        s = jnp.asarray(_MIRROR, self.offsets.dtype)
        offsets = jnp.concatenate([(s @ self.offsets[0])[None], self.offsets[1:] @ s], axis=0)
        rest = jnp.concatenate([(s @ self.rest_rotations[0] @ s)[None], s @ self.rest_rotations[1:] @ s], axis=0)
        return Skeleton(offsets, rest, self.tip_offsets @ s, side="left" if self.side == "right" else "right")


def rest_frames_numpy(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World rotations (20, 3, 3), joint positions (20, 3) and fingertips (5, 3) at θ = 0, in
    NumPy float64: the chain of `jaxhand.kinematics.forward_kinematics` at zero angles, without
    tracing JAX (for building models from meshes)."""
    offsets = np.asarray(skeleton.offsets, dtype=np.float64)
    rest = np.asarray(skeleton.rest_rotations, dtype=np.float64)
    world_r = np.zeros_like(rest)
    world_t = np.zeros_like(offsets)
    for j, parent in enumerate(PARENTS):  # parents precede children
        if parent < 0:
            world_r[j], world_t[j] = rest[j], offsets[j]
        else:
            world_r[j] = world_r[parent] @ rest[j]
            world_t[j] = world_r[parent] @ offsets[j] + world_t[parent]
    tp = np.asarray(TIP_PARENTS)
    tips = np.einsum("jab,jb->ja", world_r[tp], np.asarray(skeleton.tip_offsets, dtype=np.float64)) + world_t[tp]
    return world_r, world_t, tips


def fingertips_on_skin(skeleton: Skeleton, vertices: Float[ArrayLike, "V 3"], faces) -> Skeleton:
    """`skeleton` with each fingertip at the end of its finger on the skin
    (`jaxhand.fingertips`): moved along the line of its last bone to where that line leaves the
    surface for the last time.

    **Arguments:**

    - `skeleton`: the skeleton, at rest inside the mesh (both in the same world frame).
    - `vertices`: (V, 3) the surface's vertices at the skeleton's rest posture (θ = 0) [m].
    - `faces`: (F, 3) its triangles (vertex indices).

    **Returns:** a `Skeleton` whose `tip_offsets` point the same way as `skeleton`'s, each as
    long as the distance from the joint that carries the tip to the skin along that direction.

    **Raises:** `ValueError` for a bad mesh (`jaxhand.fingertips.skin_reach`), a tip that lies on
    its joint, or a finger whose bone line never crosses the surface.
    """
    tips = jnp.asarray(_tip_offsets_on_skin(skeleton, vertices, faces), jnp.asarray(skeleton.tip_offsets).dtype)
    return Skeleton(skeleton.offsets, skeleton.rest_rotations, tips, side=skeleton.side)


def _tip_offsets_on_skin(skeleton: Skeleton, vertices, faces) -> np.ndarray:
    """`fingertips_on_skin`'s tip offsets (5, 3), in NumPy float64."""
    from .fingertips import skin_reach

    world_r, world_t, _ = rest_frames_numpy(skeleton)
    old = np.asarray(skeleton.tip_offsets, dtype=np.float64)
    length = np.linalg.norm(old, axis=1)
    flat = [f"{FINGER_NAMES[f]} ({f}_tip)" for f, n in zip(FINGERS, length) if not n > 0]
    if flat:
        raise ValueError(f"fingertips_on_skin: the tip of the {', '.join(flat)} lies on its joint: no bone direction")
    local = old / length[:, None]
    joints = np.asarray(TIP_PARENTS)
    reach = skin_reach(world_t[joints], np.einsum("kab,kb->ka", world_r[joints], local), vertices, faces)
    missing = [f"{FINGER_NAMES[f]} ({f}_tip)" for f, r in zip(FINGERS, reach) if not np.isfinite(r)]
    if missing:
        raise ValueError(
            f"fingertips_on_skin: the line of the last bone of the {', '.join(missing)} never crosses the surface "
            "(the mesh does not hold that finger at the skeleton's rest posture)"
        )
    return reach[:, None] * local


def skeleton_from_webxr_frames(frames: dict[str, np.ndarray], side: Literal["right", "left"] = "right") -> Skeleton:
    """Build a `Skeleton` from world transforms of the 25 WebXR joints (see `webxr_joint_frames`).

    Joint positions are taken exactly; each frame is the WebXR frame re-expressed in our axes
    (``WEBXR_FROM_OURS``). A WebXR left hand's frames are the mirror images of a right hand's
    with x negated, which is exactly our `Skeleton.mirrored` convention, so a left-hand file
    needs only ``side="left"``.
    """
    keyed = dict(zip(KEYPOINT_NAMES, WEBXR_JOINT_NAMES))
    world_r, world_p = {}, {}
    for ours in JOINT_NAMES + TIP_NAMES:
        m = frames[keyed[ours]]
        r = m[:3, :3] @ WEBXR_FROM_OURS
        world_r[ours], world_p[ours] = r, m[:3, 3]
    offsets = np.zeros((N_JOINTS, 3))
    rest = np.zeros((N_JOINTS, 3, 3))
    for j, name in enumerate(JOINT_NAMES):
        if PARENTS[j] < 0:
            offsets[j], rest[j] = world_p[name], world_r[name]
        else:
            pname = JOINT_NAMES[PARENTS[j]]
            offsets[j] = world_r[pname].T @ (world_p[name] - world_p[pname])
            rest[j] = world_r[pname].T @ world_r[name]
    tips = np.stack(
        [world_r[JOINT_NAMES[p]].T @ (world_p[t] - world_p[JOINT_NAMES[p]]) for t, p in zip(TIP_NAMES, TIP_PARENTS)]
    )
    return Skeleton(on_device(offsets), on_device(rest), on_device(tips), side=side)  # no eager op compiles


def default_data_path(name: str = "right.glb"):
    """Path of a file vendored in ``jaxhand/data`` (the WebXR generic hand, MIT)."""
    return resources.files("jaxhand") / "data" / name


@cache
def _default_frames() -> dict[str, np.ndarray]:
    return webxr_joint_frames(default_data_path("right.glb"))


@cache
def _default_tip_offsets() -> np.ndarray:
    from .gltf import gltf_rest_vertices, read_gltf_skin

    # NumPy float64, so that a later jax_enable_x64 gets float64 tips like the other leaves
    skin = read_gltf_skin(default_data_path("right.glb"))
    return _tip_offsets_on_skin(skeleton_from_webxr_frames(_default_frames()), gltf_rest_vertices(skin), skin.faces)


def default_skeleton(side: Literal["right", "left"] = "right") -> Skeleton:
    """A realistic adult right hand (about 0.19 m wrist to middle tip), from the WebXR generic
    hand: its joint positions exactly, in the file's world frame, so the skeleton sits inside
    that mesh, and each fingertip at the end of its finger, where its last bone leaves the
    file's skin (`jaxhand.fingertips.fingertips_on_skin`; the file's own tip nodes sit about
    1 cm inside, near the fingertip pad's centre). ``side="left"`` returns its mirror image."""
    if side not in ("right", "left"):
        raise ValueError(f"default_skeleton: side must be 'right' or 'left', got {side!r}")
    skel = skeleton_from_webxr_frames(_default_frames())
    skel = Skeleton(skel.offsets, skel.rest_rotations, on_device(_default_tip_offsets()), side="right")
    return skel.mirrored() if side == "left" else skel
