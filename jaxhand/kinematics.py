"""Forward kinematics: joint angles to world transforms of every joint frame and fingertip.

A pure function of (skeleton, theta). The kernel is written for one hand and vmapped over any
leading batch shape; the chain is composed level by level (wrist, then all CMCs, then all
MCPs, ...), so a batch of hands costs five small batched matrix products, not twenty.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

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
from ._checks import check_finite, check_trailing_shape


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
        return self.transforms[..., :3, 3]

    @property
    def keypoints(self) -> Float[Array, "*batch 25 3"]:
        """Joints and tips in WebXR order (`jaxhand.skeleton.KEYPOINT_NAMES`) [m]."""
        points = jnp.concatenate([self.positions, self.tips], axis=-2)
        return points[..., _KEYPOINT_GATHER, :]


def _axis_rotations(theta: Float[Array, "25"], abduction_sign: float) -> Float[Array, "20 3 3"]:
    """Per-joint DOF rotation ``Rz(abduction) @ Rx(flexion)`` (identity for joints without DOF)."""
    flex = jnp.zeros(N_JOINTS, theta.dtype).at[_X_JOINT].set(theta[_X_DOF])
    abd = jnp.zeros(N_JOINTS, theta.dtype).at[_Z_JOINT].set(abduction_sign * theta[_Z_DOF])
    cx, sx, cz, sz = jnp.cos(flex), jnp.sin(flex), jnp.cos(abd), jnp.sin(abd)
    zero = jnp.zeros_like(flex)
    # Rz @ Rx, written out: rows of [[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]] @ [[1, 0, 0], [0, cx, -sx], [0, sx, cx]].
    rows = [
        [cz, -sz * cx, sz * sx],
        [sz, cz * cx, -cz * sx],
        [zero, sx, cx],
    ]
    return jnp.stack([jnp.stack(r, axis=-1) for r in rows], axis=-2)


def _fk_single(skeleton: Skeleton, theta: Float[Array, "25"], root: Float[Array, "4 4"] | None):
    local_r = skeleton.rest_rotations @ _axis_rotations(theta, skeleton.abduction_sign)
    world_r = jnp.zeros_like(local_r)
    world_t = jnp.zeros_like(skeleton.offsets)
    if root is None:
        world_r = world_r.at[0].set(local_r[0])
        world_t = world_t.at[0].set(skeleton.offsets[0])
    else:
        world_r = world_r.at[0].set(root[:3, :3] @ local_r[0])
        world_t = world_t.at[0].set(root[:3, :3] @ skeleton.offsets[0] + root[:3, 3])
    for level in _LEVELS[1:]:
        parent = _PARENTS[level]
        pr = world_r[parent]
        world_r = world_r.at[level].set(pr @ local_r[level])
        world_t = world_t.at[level].set(jnp.einsum("jab,jb->ja", pr, skeleton.offsets[level]) + world_t[parent])
    tp = np.array(TIP_PARENTS)
    tips = jnp.einsum("jab,jb->ja", world_r[tp], skeleton.tip_offsets) + world_t[tp]
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], theta.dtype), (N_JOINTS, 1, 4))
    transforms = jnp.concatenate([jnp.concatenate([world_r, world_t[:, :, None]], axis=-1), bottom], axis=-2)
    return transforms, tips


def forward_kinematics(
    skeleton: Skeleton,
    theta: Float[Array, "*batch 25"],
    root: Float[Array, "*batch 4 4"] | None = None,
) -> Kinematics:
    """World transforms of every joint frame and the fingertip positions.

    **Arguments:**

    - `skeleton`: the hand's `Skeleton`.
    - `theta`: (*batch, 25) joint angles [rad] in `DOF_NAMES` order; any leading batch shape.
    - `root`: optional (*batch, 4, 4) rigid world transform applied to the whole hand (about the
      world origin), for instance the hand's pose in a camera rig.

    **Returns:** a `Kinematics` with `transforms` (*batch, 20, 4, 4) and `tips` (*batch, 5, 3).
    """
    theta = jnp.asarray(theta)
    check_trailing_shape("theta", theta, (N_DOF,))
    theta = check_finite("theta", theta)
    theta = theta.astype(jnp.result_type(theta.dtype, skeleton.offsets.dtype, float))
    batch = theta.shape[:-1]
    flat = theta.reshape(-1, N_DOF)
    if root is None:
        transforms, tips = jax.vmap(lambda t: _fk_single(skeleton, t, None))(flat)
    else:
        root = jnp.asarray(root, theta.dtype)
        check_trailing_shape("root", root, (4, 4))
        root = jnp.broadcast_to(root, batch + (4, 4)).reshape(-1, 4, 4)
        transforms, tips = jax.vmap(lambda t, r: _fk_single(skeleton, t, r))(flat, root)
    return Kinematics(transforms.reshape(batch + (N_JOINTS, 4, 4)), tips.reshape(batch + (5, 3)))


def rest_transforms(skeleton: Skeleton) -> Float[Array, "20 4 4"]:
    """World transforms of the joint frames at ``theta = 0``."""
    return forward_kinematics(skeleton, jnp.zeros(N_DOF, skeleton.offsets.dtype)).transforms


def rigid_inverse(transforms: Float[Array, "*batch 4 4"]) -> Float[Array, "*batch 4 4"]:
    """Inverse of rigid 4x4 transforms (rotation transposed), exact and cheap."""
    r = jnp.swapaxes(transforms[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ab,...b->...a", r, transforms[..., :3, 3])
    out = jnp.concatenate([r, t[..., None]], axis=-1)
    bottom = jnp.broadcast_to(transforms[..., 3:, :], out.shape[:-2] + (1, 4))
    return jnp.concatenate([out, bottom], axis=-2)


def skinning_transforms(
    skeleton: Skeleton,
    theta: Float[Array, "*batch 25"],
    root: Float[Array, "*batch 4 4"] | None = None,
) -> Float[Array, "*batch 20 4 4"]:
    """Transforms that carry a rest-pose point rigidly attached to joint frame j to its posed
    place: ``posed_j @ inverse(rest_j)`` (*batch, 20, 4, 4). Feed them to `jaxhand.skin`."""
    posed = forward_kinematics(skeleton, theta, root).transforms
    return posed @ rigid_inverse(rest_transforms(skeleton))
