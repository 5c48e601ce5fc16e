"""Forward kinematics: joint angles to world transforms of every joint frame and fingertip.

A pure function of (skeleton, theta), for any leading batch shape. Inside, the batch is the
minor axis (arrays of shape (joints, 3, 3, batch)) so that XLA fuses the whole chain into a few
loops vectorised over hands, and the chain is composed level by level (wrist, then all CMCs,
then all MCPs, ...): five fused steps, not twenty dependent 3x3 products per hand.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import array_module, check_concrete_root, check_finite, check_trailing_shape
from .compilation_cache import cacheable_jit, on_device
from .skeleton import (
    DOF_AXIS,
    DOF_JOINT,
    KEYPOINT_JOINT_INDEX,
    KEYPOINT_NAMES,
    KEYPOINT_TIP_INDEX,
    N_DOF,
    N_JOINTS,
    PARENTS,
    TIP_PARENTS,
    Skeleton,
)


def _levels() -> list[np.ndarray]:
    depth = [0] * N_JOINTS
    for j, p in enumerate(PARENTS):
        depth[j] = 0 if p < 0 else depth[p] + 1
    return [np.array([j for j in range(N_JOINTS) if depth[j] == d]) for d in range(max(depth) + 1)]


_LEVELS = _levels()
_PARENTS = np.array(PARENTS)
_X_DOF = np.array([i for i, a in enumerate(DOF_AXIS) if a == "x"])
_Z_DOF = np.array([i for i, a in enumerate(DOF_AXIS) if a == "z"])
_X_JOINT = np.array(DOF_JOINT)[_X_DOF]
_Z_JOINT = np.array(DOF_JOINT)[_Z_DOF]


def _keypoint_gather() -> np.ndarray:
    """Order in which `Kinematics.keypoints` gathers the stacked [joint positions; tips]."""
    joints, tips = iter(KEYPOINT_JOINT_INDEX), iter(KEYPOINT_TIP_INDEX)
    return np.array([N_JOINTS + next(tips) if n.endswith("_tip") else next(joints) for n in KEYPOINT_NAMES])


_KEYPOINT_GATHER = _keypoint_gather()


class Kinematics(eqx.Module):
    """Result of `forward_kinematics`.

    **Fields:**

    - `transforms`: (*batch, 20, 4, 4) world transform of every joint frame (columns of the
      rotation part are the joint's x, y, z axes in world coordinates; translation in metres).
    - `tips`: (*batch, 5, 3) world positions of the fingertips T, I, M, R, L [m].
    """

    transforms: Float[Array, "*batch 20 4 4"]
    tips: Float[Array, "*batch 5 3"]

    @property
    def positions(self) -> Float[Array, "*batch 20 3"]:
        """World positions of the 20 joints [m]."""
        if array_module(self.transforms) is np:  # on the host: an eager slice compiles a program per shape
            return on_device(np.asarray(self.transforms)[..., :3, 3])
        return self.transforms[..., :3, 3]

    @property
    def keypoints(self) -> Float[Array, "*batch 25 3"]:
        """Joints and tips in WebXR order (`jaxhand.skeleton.KEYPOINT_NAMES`) [m]."""
        if array_module(self.transforms, self.tips) is np:  # on the host (see `positions`)
            points = np.concatenate([np.asarray(self.transforms)[..., :3, 3], np.asarray(self.tips)], axis=-2)
            return on_device(points[..., _KEYPOINT_GATHER, :])
        points = jnp.concatenate([self.positions, self.tips], axis=-2)
        return points[..., _KEYPOINT_GATHER, :]


def _dof_source() -> tuple[np.ndarray, np.ndarray]:
    """For each joint, the index in a zero-padded theta (26 rows) of its flexion and abduction."""
    flex_src = np.full(N_JOINTS, N_DOF)
    abd_src = np.full(N_JOINTS, N_DOF)
    flex_src[_X_JOINT], abd_src[_Z_JOINT] = _X_DOF, _Z_DOF
    return flex_src, abd_src


_FLEX_SRC, _ABD_SRC = _dof_source()


def _mm(a, b):
    """Products of 3x3 matrices stored (n, 3, 3, B), batch minor: multiply-and-sum that XLA fuses
    and vectorises over the batch (tiny matmuls with a 3-wide minor axis do not vectorise)."""
    rows = [[a[:, i, 0] * b[:, 0, k] + a[:, i, 1] * b[:, 1, k] + a[:, i, 2] * b[:, 2, k] for k in range(3)] for i in range(3)]
    return jnp.stack([jnp.stack(r, axis=1) for r in rows], axis=1)


def _mv(a, v):
    """(n, 3, 3, B) matrices times (n, 3, B) vectors."""
    return jnp.stack([a[:, i, 0] * v[:, 0] + a[:, i, 1] * v[:, 1] + a[:, i, 2] * v[:, 2] for i in range(3)], axis=1)


def _level_parents() -> list[np.ndarray]:
    """For each level after the wrist, the index of each joint's parent within the level above."""
    out = []
    for above, level in zip(_LEVELS[:-1], _LEVELS[1:]):
        position = {j: i for i, j in enumerate(above)}
        out.append(np.array([position[_PARENTS[j]] for j in level]))
    return out


_LEVEL_PARENTS = _level_parents()
_SKELETON_TRAILING = {"offsets": (N_JOINTS, 3), "rest_rotations": (N_JOINTS, 3, 3), "tip_offsets": (len(TIP_PARENTS), 3)}
_LEVEL_ORDER = np.concatenate(_LEVELS)
_JOINT_FROM_LEVEL_ORDER = np.argsort(_LEVEL_ORDER)
_TIP_IN_LEVEL_ORDER = np.array([int(np.flatnonzero(_LEVEL_ORDER == p)[0]) for p in TIP_PARENTS])


def _fk_kernel(skeleton: Skeleton, theta: Float[ArrayLike, "25 B"], root: Float[ArrayLike, "4 4 B"] | None):
    """Forward kinematics of B hands with the batch as the minor axis (see `_mm`). The skeleton's
    leaves are one hand's, or B hands' with the batch minor too (offsets (20, 3, B),
    rest_rotations (20, 3, 3, B), tip_offsets (5, 3, B))."""
    n_batch = jnp.shape(theta)[-1]
    offsets, rest, tip = skeleton.offsets, skeleton.rest_rotations, skeleton.tip_offsets
    if offsets.ndim == 2:  # one hand: a batch axis of 1 broadcasts
        offsets, rest, tip = offsets[..., None], rest[..., None], tip[..., None]
    # cos and sin of the 25 angles only (then gathered per joint, 1 and 0 for joints without
    # that DOF): transcendentals are the costly part of this kernel on CPU.
    one, zero_row = jnp.ones((1, n_batch), theta.dtype), jnp.zeros((1, n_batch), theta.dtype)
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    cx = jnp.concatenate([cos, one], axis=0)[_FLEX_SRC]
    sx = jnp.concatenate([sin, zero_row], axis=0)[_FLEX_SRC]
    cz = jnp.concatenate([cos, one], axis=0)[_ABD_SRC]
    sz = skeleton.abduction_sign * jnp.concatenate([sin, zero_row], axis=0)[_ABD_SRC]
    zero = jnp.zeros_like(cx)
    # Rz(abduction) @ Rx(flexion), written out.
    dof_r = jnp.stack(
        [jnp.stack(row, axis=1) for row in ([cz, -sz * cx, sz * sx], [sz, cz * cx, -cz * sx], [zero, sx, cx])], axis=1
    )  # (20, 3, 3, B)
    local_r = _mm(rest, dof_r)
    offsets = jnp.broadcast_to(offsets, (N_JOINTS, 3, n_batch))
    r0, t0 = local_r[:1], offsets[:1]
    if root is not None:
        r0, t0 = _mm(root[None, :3, :3], r0), _mv(root[None, :3, :3], t0) + root[None, :3, 3]
    rs, ts = [r0], [t0]
    for level, parent in zip(_LEVELS[1:], _LEVEL_PARENTS):
        pr, pt = rs[-1][parent], ts[-1][parent]
        rs.append(_mm(pr, local_r[level]))
        ts.append(_mv(pr, offsets[level]) + pt)
    world_r = jnp.concatenate(rs, axis=0)  # level order
    world_t = jnp.concatenate(ts, axis=0)
    tip_offsets = jnp.broadcast_to(tip, (len(TIP_PARENTS), 3, n_batch))
    tips = _mv(world_r[_TIP_IN_LEVEL_ORDER], tip_offsets) + world_t[_TIP_IN_LEVEL_ORDER]
    world_r, world_t = world_r[_JOINT_FROM_LEVEL_ORDER], world_t[_JOINT_FROM_LEVEL_ORDER]
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], theta.dtype)[None, None, :, None], (N_JOINTS, 1, 4, n_batch))
    transforms = jnp.concatenate([jnp.concatenate([world_r, world_t[:, :, None]], axis=2), bottom], axis=1)
    return jnp.moveaxis(transforms, -1, 0), jnp.moveaxis(tips, -1, 0)


def forward_kinematics(
    skeleton: Skeleton,
    theta: Float[ArrayLike, "*batch 25"],
    root: Float[ArrayLike, "*batch 4 4"] | None = None,
) -> Kinematics:
    """World transforms of every joint frame and the fingertip positions.

    **Arguments:**

    - `skeleton`: the hand's `Skeleton`, or a batch of them (leaves with leading batch axes, as
      `Skeleton.with_bone_scales` of (*batch, 24) factors gives).
    - `theta`: (*batch, 25) joint angles [rad] in `DOF_NAMES` order; any leading batch shape.
    - `root`: optional (*batch, 4, 4) rigid world transform applied to the whole hand (about the
      world origin), for instance the hand's pose in a camera rig.

    The batch axes of `theta`, `root` and the skeleton broadcast together (one posture under
    several roots, one root for many postures).

    **Returns:** a `Kinematics` with `transforms` (*batch, 20, 4, 4) and `tips` (*batch, 5, 3).

    **Raises:** `ValueError` for wrong shapes (while tracing); for NaN or inf in `theta`,
    `root` or the skeleton's leaves (under jit too, `eqx.error_if`); and, when `root` is
    concrete (not traced), for a root that is not rigid within `jaxhand._checks.RIGID_TOL` (1e-4) (orthonormal rotation,
    det +1, last row 0 0 0 1). A traced root is only checked to be finite: inside your own jit,
    keep it rigid yourself (e.g. build it from a rotation parametrisation).
    """
    if not isinstance(skeleton, Skeleton):
        raise ValueError(f"skeleton: expected a jaxhand Skeleton, got {type(skeleton).__name__}")
    check_concrete_root(root)
    return _forward_kinematics(skeleton, theta, root)


@cacheable_jit
def _forward_kinematics(skeleton: Skeleton, theta, root) -> Kinematics:
    theta = jnp.asarray(theta)
    check_trailing_shape("theta", theta, (N_DOF,))
    theta = check_finite("theta", theta)
    skeleton = eqx.tree_at(
        lambda s: (s.offsets, s.rest_rotations, s.tip_offsets),
        skeleton,
        tuple(check_finite(f"skeleton.{n}", getattr(skeleton, n)) for n in ("offsets", "rest_rotations", "tip_offsets")),
    )
    theta = theta.astype(jnp.result_type(theta.dtype, skeleton.offsets.dtype, float))
    if root is not None:
        root = jnp.asarray(root, theta.dtype)
        check_trailing_shape("root", root, (4, 4))
        root = check_finite("root", root)
    # A batch of skeletons (leaves with leading axes: `Skeleton.with_bone_scales` of (*batch, 24)
    # factors, a batched fit's `PoseFit.skeleton`) broadcasts against theta's and root's batch.
    for name, trailing in _SKELETON_TRAILING.items():
        check_trailing_shape(f"skeleton.{name}", getattr(skeleton, name), trailing)
    skeleton_batch = {n: getattr(skeleton, n).shape[: -len(t)] for n, t in _SKELETON_TRAILING.items()}
    shapes = {"theta": theta.shape[:-1], **({} if root is None else {"root": root.shape[:-2]})}
    shapes.update({f"skeleton.{n}": b for n, b in skeleton_batch.items()})
    try:
        batch = np.broadcast_shapes(*shapes.values())
    except ValueError:
        given = ", ".join(f"{n} {b}" for n, b in shapes.items())
        raise ValueError(f"forward_kinematics: the batch axes of theta, root and the skeleton's leaves must broadcast, got {given}") from None
    flat = jnp.broadcast_to(theta, batch + (N_DOF,)).reshape(-1, N_DOF).T
    if root is not None:
        root = jnp.moveaxis(jnp.broadcast_to(root, batch + (4, 4)).reshape(-1, 4, 4), 0, -1)
    if any(skeleton_batch.values()):  # batch-minor leaves, as the kernel takes them
        skeleton = eqx.tree_at(
            lambda s: (s.offsets, s.rest_rotations, s.tip_offsets),
            skeleton,
            tuple(
                jnp.moveaxis(jnp.broadcast_to(getattr(skeleton, n), batch + t).reshape((-1,) + t), 0, -1)
                for n, t in _SKELETON_TRAILING.items()
            ),
        )
    transforms, tips = _fk_kernel(skeleton, flat, root)
    return Kinematics(transforms.reshape(batch + (N_JOINTS, 4, 4)), tips.reshape(batch + (5, 3)))


def rest_transforms(skeleton: Skeleton) -> Float[Array, "20 4 4"]:
    """World transforms of the joint frames at ``theta = 0``."""
    return forward_kinematics(skeleton, jnp.zeros(N_DOF, skeleton.offsets.dtype)).transforms


def rigid_inverse(transforms: Float[ArrayLike, "*batch 4 4"]) -> Float[Array, "*batch 4 4"]:
    """Inverse of rigid 4x4 transforms (rotation transposed), exact and cheap."""
    r = jnp.swapaxes(transforms[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ab,...b->...a", r, transforms[..., :3, 3])
    out = jnp.concatenate([r, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(transforms[..., 3:, :], out.shape[:-2] + (1, 4))
    return jnp.concatenate([out, bottom], axis=-2)


def skinning_transforms(
    skeleton: Skeleton,
    theta: Float[ArrayLike, "*batch 25"],
    root: Float[ArrayLike, "*batch 4 4"] | None = None,
) -> Float[Array, "*batch 20 4 4"]:
    """Transforms that carry a rest-pose point rigidly attached to joint frame j to its posed
    place: ``posed_j @ inverse(rest_j)`` (*batch, 20, 4, 4). Feed them to `jaxhand.skin`."""
    posed = forward_kinematics(skeleton, theta, root).transforms
    return posed @ rigid_inverse(rest_transforms(skeleton))
