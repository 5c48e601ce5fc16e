"""The keypoint fit of `fit_pose`: angles, the hand's root and its size from landmarks, for many
frames at once.

**Objective** (per frame; `jaxhand.fitting.pose_fit` documents the model)::

    ½ Σ_l w_k ρ(c_l |e_l|² / σ_l²)  +  E(θ)/T  +  ½ (log s / σ_s)²  +  ½ Σ_b (log b_b / σ_b)²

with ``e_l`` each landmark's 2-D error [px] in each view or 3-D error [m], ``c_l`` its confidence
(0 where unseen), ``σ_l`` its noise level, ``w_k`` the term's weight, ρ the robust loss
(`jaxhand.fitting.robust`), ``E`` the hand's energy at τ̂ = 0 and ``T`` the prior temperature,
``s`` the size factor and ``b_b`` the per-bone factors. It is the negative log posterior of the
posture (and root, size) under Gaussian (or heavier-tailed) landmark noise and the Gaussian
posture prior ``exp(−E(θ)/T)``; with ``KeypointFitParams.prior_dof`` finite, ``E(θ)/T`` is
replaced by the cost of a Student-t with that Gaussian's mean and scale (`_prior_cost`),
reweighted like the robust loss. The final Gauss-Newton matrix (`KeypointSolution.posterior_h`)
gives the posterior's spread (`posterior_spread`).

**Parameters:** the bounded angles ``u`` (`bounded_angles`; known angles are held: their
columns are zero and their diagonal one, so the program is the same for every mask), and with
``root="estimate"`` a rotation increment ω [rad] and a translation increment δ [units of 0.1 m]
applied as ``R ← exp([ω]×) R`` about the wrist and re-linearised after every accepted step (so
ω is always 0 where the Jacobian is taken: no singular parametrisation), ``log s`` and the 24
``log b``.

**Solver.** Levenberg-Marquardt with Marquardt's diagonal scaling and Nielsen's damping update
on the robust objective, its Gauss-Newton matrix from the weights ``ρ'`` of the current
residuals (iterative reweighting inside the solve), Cholesky on the p x p normal equations (p
at most 56). Jacobians are analytic: a revolute DOF moves an attached point ``q`` by
``axis × (q − joint)``, the root rotation by ``ω × (q − wrist)``, the size by ``q − wrist``, a
bone factor by the bone's vector. The normal matrix goes through the 3-D Jacobian: each
landmark's pixel rows in every view fold into one 3x3 weight ``Σ_c w Pᵀ P`` (P the projection's
derivative), and each finger's landmarks fill only its own and the global parameters' blocks.
`max_steps` and the number of rounds are traced (one program for every count); fits of a few
frames are compiled with XLA's backend optimisation off (`jaxhand.fitting.pose_keypoints.SMALL_BATCH`),
larger batches on the CPU without XLA's YNNPACK fusions, and both on the CPU with XLA's older
loop emitter, which compiles the solver's many small kernels faster
(`pose_keypoints.BATCH_COMPILER_OPTIONS`, `pose_keypoints.SMALL_BATCH_COMPILER_OPTIONS`).
All frames run in one program with the frame as a leading
axis (no ``vmap`` of a solver loop); each stops updating when its own step converges. A round
over more than `LOOP_FRAMES` frames runs that many at a time, each iteration on the first
frames not yet finished, so that the few slow frames of a large batch do not hold up every
frame's iterations (most converge in two to five steps). A first round runs with a robust scale `WIDE_SCALE` times wider
(graduated non-convexity), so that landmarks far from the start are not rejected before the
fit has come near them. With an unknown noise level, `rounds` passes re-estimate it between
solves from the weighted residuals, with the effective number of parameters
``tr(H_data H⁻¹)`` subtracted (the prior takes up part of the parameters) and a weak prior (two
pseudo-observations at 3% of the landmarks' spread) so that data that fit exactly do not drive
the level to zero.

This is hand-written rather than `optimistix.least_squares` under ``vmap`` because compile time
and throughput are part of the task: see benchmarks/results/pose_world.md (the optimistix rows).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxhand.camera import Camera
from jaxhand.compilation_cache import deferred_checks, on_device
from jaxhand.dynamics import total_energy
from jaxhand.equilibrium import complete_posture, spd_solve
from jaxhand.hand import Hand
from jaxhand.kinematics import rigid_inverse
from jaxhand.skeleton import BONE_NAMES, DOF_AXIS, DOF_JOINT, DOF_NAMES, KEYPOINT_NAMES, N_BONES, N_DOF, N_JOINTS, PARENTS, TIP_PARENTS

from .bounded_angles import joint_bounds
from .keypoint_conventions import KEYPOINT_JOINT, KeypointConvention
from .pnp import solve_pnp
from .rigid import kabsch, rigid_matrix, so3_exp
from .robust import loss_index, rho_and_weight

__all__ = [
    "KeypointData", "KeypointFitConfig", "KeypointFitParams", "KeypointSolution", "solve_keypoints", "model_arrays", "TRANSLATION_UNIT",
]

TRANSLATION_UNIT = 0.1
"""[m] The root translation increment's unit (a hand's size, so all parameters are O(1))."""
WIDE_SCALE = 10.0
"""The first round's robust scale, in units of the loss's own (see `solve_keypoints`)."""
NOISE_PRIOR_COUNT = 2.0
NOISE_PRIOR_FRACTION = 0.03

# ------------------------------------------------------------------------------------------
# Static topology. Inside an evaluation arrays hold the frame as their last (minor) axis and
# joints, DOF and landmarks along the first, picked by static indices: XLA then fuses the work
# into loops vectorised over frames (as in `jaxhand.kinematics`).


def _ancestors(j: int) -> list[int]:
    out = []
    while j >= 0:
        out.append(j)
        j = PARENTS[j]
    return out


def _levels():
    depth = [len(_ancestors(j)) - 1 for j in range(N_JOINTS)]
    return [np.array([j for j in range(N_JOINTS) if depth[j] == d]) for d in range(max(depth) + 1)]


_LEVELS = _levels()
_LEVEL_ORDER = np.concatenate(_LEVELS)
_JOINT_FROM_LEVEL = np.argsort(_LEVEL_ORDER)
_LEVEL_PARENT_POS = [np.array([int(np.flatnonzero(above == PARENTS[j])[0]) for j in level]) for above, level in zip(_LEVELS[:-1], _LEVELS[1:])]
_PARENTS = np.array(PARENTS)
_TIP_PARENTS = np.array(TIP_PARENTS)
_DOF_JOINT = np.array(DOF_JOINT)
_X_DOF = np.array([i for i, a in enumerate(DOF_AXIS) if a == "x"])
_Z_DOF = np.array([i for i, a in enumerate(DOF_AXIS) if a == "z"])
_FLEX_SRC = np.full(N_JOINTS, N_DOF)  # index into theta padded with a zero row
_ABD_SRC = np.full(N_JOINTS, N_DOF)
_FLEX_SRC[_DOF_JOINT[_X_DOF]] = _X_DOF
_ABD_SRC[_DOF_JOINT[_Z_DOF]] = _Z_DOF
_FLEX_OF_DOF = _FLEX_SRC[_DOF_JOINT]  # the flexion DOF at each DOF's joint
_IS_Z = np.array([a == "z" for a in DOF_AXIS])

_KP_JOINT = np.array(KEYPOINT_JOINT)
_TIP_KP = tuple(KEYPOINT_NAMES.index(f"{f}_tip") for f in "TIMRL")
# keypoint k (of 25) moves with DOF j / with bone b (BONE_NAMES order)
_DOF_INCIDENCE = np.array([[DOF_JOINT[j] in _ancestors(int(_KP_JOINT[k])) for j in range(N_DOF)] for k in range(25)], float)
_BONE_INCIDENCE = np.zeros((25, N_BONES))
for _k in range(25):
    for _j in _ancestors(int(_KP_JOINT[_k]))[:-1]:  # every bone on the chain but the wrist
        _BONE_INCIDENCE[_k, _j - 1] = 1.0
    if _k in _TIP_KP:
        _BONE_INCIDENCE[_k, N_JOINTS - 1 + _TIP_KP.index(_k)] = 1.0
_KP_ORDER = np.array([N_JOINTS + _TIP_KP.index(k) if k in _TIP_KP else int(_KP_JOINT[k]) for k in range(25)])

# Fingers: their DOF are contiguous in DOF_NAMES; their bones, in BONE_NAMES order
_FINGERS = "TIMRL"
_FINGER_DOFS = [np.array([i for i, n in enumerate(DOF_NAMES) if n[0] == f]) for f in _FINGERS]
_FINGER_BONES = [np.array([i for i, n in enumerate(BONE_NAMES) if n[0] == f]) for f in _FINGERS]
assert all(np.all(np.diff(d) == 1) for d in _FINGER_DOFS)
_BONES_INTERNAL = np.concatenate(_FINGER_BONES)  # internal (finger-grouped) order -> BONE_NAMES index
_BONES_FROM_INTERNAL = np.argsort(_BONES_INTERNAL)


def _keypoint_finger(k: int) -> int:
    return -1 if KEYPOINT_NAMES[k] == "W" else _FINGERS.index(KEYPOINT_NAMES[k][0])


class _Layout:
    """A convention's landmarks sorted by finger (the wrist's first): the slices of each
    finger's landmarks and each landmark's finger."""

    def __init__(self, conv: KeypointConvention):
        groups = []
        for a, c in zip(conv.anchors, conv.partner_or_anchor):
            fa, fc = _keypoint_finger(a), _keypoint_finger(c)
            if fa >= 0 and fc >= 0 and fa != fc:
                raise ValueError(f"convention {conv.name!r}: a landmark blends keypoints of two fingers")
            groups.append(max(fa, fc))
        self.order = np.argsort(np.array(groups), kind="stable")
        self.inverse = np.argsort(self.order)
        g = np.array(groups)[self.order]
        self.slices = [(int(np.searchsorted(g, f)), int(np.searchsorted(g, f, side="right"))) for f in range(5)]
        self.anchors = np.asarray(conv.anchors)[self.order]
        self.partners = np.asarray(conv.partner_or_anchor)[self.order]


# ------------------------------------------------------------------------------------------
# Inputs and outputs


class KeypointData(eqx.Module):
    """Keypoint observations of B frames, ready for `solve_keypoints` (see `fit_pose`).

    2-D (None when absent): `pixels` (B, C, L, 2) [px]; `conf2` (B, C, L) confidence, 0 where
    unseen; `noise2` (B, C, L) noise levels [px] (relative levels when estimated); `weight2` ()
    the term's weight; `cameras` the (C,) views; `conv2` the convention. 3-D likewise with
    `points` (B, L, 3) [m]. `known_mask` (B, 25), `known_values` (B, 25) [rad], `root` (B, 4, 4)
    (the known root, or ignored), `init` (B, 25) the starting posture [rad], or with
    `start_input` (25,) [N·m] the start is ``complete_posture`` of the known angles under those
    direct inputs (computed in the fit's program; `init` then only gives the batch and dtype).
    """

    pixels: Float[Array, "B C L 2"] | None
    conf2: Float[Array, "B C L"] | None
    noise2: Float[Array, "B C L"] | None
    weight2: Float[Array, ""] | None
    cameras: Camera | None
    conv2: KeypointConvention | None
    points: Float[Array, "B L 3"] | None
    conf3: Float[Array, "B L"] | None
    noise3: Float[Array, "B L"] | None
    weight3: Float[Array, ""] | None
    conv3: KeypointConvention | None
    known_mask: Bool[Array, "B 25"]
    known_values: Float[Array, "B 25"]
    root: Float[Array, "B 4 4"]
    init: Float[Array, "B 25"]
    model2: tuple | None = None  # (o1, o2, rest landmarks, palm plane (centre, basis)): `model_arrays`
    model3: tuple | None = None
    start_input: Float[Array, "25"] | None = None


_FRAME_FIELDS = ("pixels", "conf2", "noise2", "points", "conf3", "noise3", "known_mask", "known_values", "root", "init")


def first_frames(data: KeypointData, n: int) -> KeypointData:
    """`data` with its first `n` frames, sliced on the host (an eager slice would compile a
    program per shape)."""
    fields = [k for k in _FRAME_FIELDS if getattr(data, k) is not None]
    return eqx.tree_at(lambda d: [getattr(d, k) for k in fields], data, [on_device(np.asarray(getattr(data, k))[:n]) for k in fields])


def model_arrays(hand: Hand, conv: KeypointConvention, dtype) -> tuple:
    """What the fit needs of a convention on this hand, computed once outside the compiled
    program (NumPy for a concrete hand): the offsets ``(o₁, o₂)`` (L, 3) in the anchors' and
    partners' frames, the landmarks at rest (L, 3), and the plane (centre (3,), basis (3, 3),
    normal last) of the rest palm landmarks, the start's planar PnP model."""
    o1, o2 = conv.local_offsets(hand.skeleton)
    rest = conv.rest_landmarks(hand.skeleton)
    palm = np.asarray(rest)[conv.palm] if conv.palm.sum() >= 3 else np.asarray(rest)
    centre = palm.mean(0)
    _, _, vt = np.linalg.svd(palm - centre)
    basis = np.stack([vt[0], vt[1], np.cross(vt[0], vt[1])], -1)
    cast = lambda x: on_device(x, dtype)
    return cast(o1), cast(o2), cast(rest), (cast(centre), cast(basis))


LOOP_FRAMES = 128
"""The solver loop's batch: a round over more frames runs them this many at a time, each
iteration on the first frames not yet finished (see `solve_keypoints`). Smaller batches keep the
plain loop, whose program compiles a little faster (64 to 256 frames at a time do about the
same work for a batch of 1,024)."""


class KeypointFitConfig(eqx.Module):
    """Static choices of a keypoint fit (one compiled program per combination)."""

    root: str = eqx.field(static=True)  # "known" | "estimate"
    shape: str = eqx.field(static=True)  # "known" | "scale" | "bones"
    estimate_noise2: bool = eqx.field(static=True)
    estimate_noise3: bool = eqx.field(static=True)
    loss: str | None = eqx.field(static=True, default=None)  # fixes the loss at compile time (else `KeypointFitParams.loss`)
    loop_frames: int = eqx.field(static=True, default=LOOP_FRAMES)  # the solver loop's batch


class KeypointFitParams(eqx.Module):
    """Numbers of a keypoint fit (traced: changing them does not recompile)."""

    temperature: Float[Array, ""]
    robust_scale: Float[Array, ""]
    size_sigma: Float[Array, ""]
    bone_sigma: Float[Array, ""]
    rtol: Float[Array, ""]
    xtol: Float[Array, ""]
    atol: Float[Array, ""]  # [nats] a predicted decrease this small is negligible against the posterior
    loss: Int[Array, ""] = 1  # index into robust.LOSSES (traced: one program for every loss); default Cauchy
    max_steps: Int[Array, ""] = 30  # steps per round (traced: one program for every count)
    rounds: Int[Array, ""] = 2  # noise-estimation rounds (with an unknown noise level)
    prior_dof: Float[Array, ""] = np.inf  # the posture prior's Student-t degrees of freedom (inf: Gaussian)


class KeypointSolution(eqx.Module):
    """What `solve_keypoints` returns, per frame (leading axis B)."""

    theta: Float[Array, "B 25"]
    root: Float[Array, "B 4 4"]
    log_scale: Float[Array, " B"]
    log_bones: Float[Array, "B 24"]
    noise2: Float[Array, " B"]
    noise3: Float[Array, " B"]
    robust2: Float[Array, "B C L"] | None
    robust3: Float[Array, "B L"] | None
    uv: Float[Array, "B C L 2"] | None
    depth: Float[Array, "B C L"] | None
    landmarks3: Float[Array, "B L 3"] | None
    cost: Float[Array, " B"]
    data_cost: Float[Array, " B"]
    prior_cost: Float[Array, " B"]
    steps: Float[Array, " B"]
    converged: Bool[Array, " B"]
    init_rms: Float[Array, "B 2"]
    n_start_points: Float[Array, " B"]
    posterior_h: Float[Array, "B P P"]  # the Gauss-Newton matrix at the fit (see `posterior_spread`)


# ------------------------------------------------------------------------------------------
# Kinematics with per-frame bone factors (rotations do not depend on them)


def _mm(a, b):
    """Products of 3x3 matrices stored (..., 3, 3, B) with the frame minor (one broadcast
    product and one reduction, which XLA fuses into a loop vectorised over B)."""
    return jnp.sum(a[..., :, :, None, :] * b[..., None, :, :, :], axis=-3)


def _mv(a, v):
    """(..., 3, 3, B) matrices times (..., 3, B) vectors."""
    return jnp.sum(a * v[..., None, :, :], axis=-2)


def _cross(a, b):
    """Cross products along axis -2 (the xyz axis) of (..., 3, B) arrays."""
    a0, a1, a2 = a[..., 0, :], a[..., 1, :], a[..., 2, :]
    b0, b1, b2 = b[..., 0, :], b[..., 1, :], b[..., 2, :]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -2)


class _Frames(eqx.Module):
    axes: Array  # (25 DOF, 3, B) world axis of each DOF (the abduction sign applied)
    origins: Array  # (25 DOF, 3, B) the DOF's joint
    kp_r: Array  # (25, 3, 3, B) keypoint frames
    kp_p: Array  # (25, 3, B)
    bones: Array  # (24, 3, B) bone vectors, BONE_NAMES order
    wrist: Array  # (3, B)


def _frames(hand: Hand, theta, rot, trans, bone_scale) -> _Frames:
    """World frames of B postures: `theta` (25, B), root `rot` (3, 3, B), `trans` (3, B),
    `bone_scale` (24, B) in BONE_NAMES order (the wrist's own offset is never scaled)."""
    skel = hand.skeleton
    dtype = theta.dtype
    nb = theta.shape[-1]
    sign = skel.abduction_sign
    one, zero_row = jnp.ones((1, nb), dtype), jnp.zeros((1, nb), dtype)
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    cx = jnp.concatenate([cos, one])[_FLEX_SRC]
    sx = jnp.concatenate([sin, zero_row])[_FLEX_SRC]
    cz = jnp.concatenate([cos, one])[_ABD_SRC]
    sz = sign * jnp.concatenate([sin, zero_row])[_ABD_SRC]
    zero = jnp.zeros_like(cx)
    dof_r = jnp.stack([jnp.stack(r, 1) for r in ([cz, -sz * cx, sz * sx], [sz, cz * cx, -cz * sx], [zero, sx, cx])], 1)
    local = _mm(skel.rest_rotations.astype(dtype)[..., None], dof_r)  # (20, 3, 3, B)
    off = skel.offsets.astype(dtype)
    scale = jnp.concatenate([jnp.ones((1, nb), dtype), bone_scale[: N_JOINTS - 1]])  # per joint
    offsets = off[:, :, None] * scale[:, None, :]
    rs = [_mm(rot[None], local[:1])]
    ps = [_mv(rot[None], offsets[:1]) + trans[None]]
    for level, parent in zip(_LEVELS[1:], _LEVEL_PARENT_POS):
        pr = rs[-1][parent]
        rs.append(_mm(pr, local[level]))
        ps.append(_mv(pr, offsets[level]) + ps[-1][parent])
    r = jnp.concatenate(rs)[_JOINT_FROM_LEVEL]
    p = jnp.concatenate(ps)[_JOINT_FROM_LEVEL]
    tip_off = skel.tip_offsets.astype(dtype)[:, :, None] * bone_scale[N_JOINTS - 1 :, None, :]
    tips = p[_TIP_PARENTS] + _mv(r[_TIP_PARENTS], tip_off)
    rj = r[_DOF_JOINT]  # (25, 3, 3, B)
    fl = jnp.concatenate([theta, zero_row])[_FLEX_OF_DOF]  # (25, B)
    z_axes = sign * (jnp.sin(fl)[:, None] * rj[:, :, 1] + jnp.cos(fl)[:, None] * rj[:, :, 2])
    axes = jnp.where(_IS_Z[:, None, None], z_axes, rj[:, :, 0])
    kp_p = jnp.concatenate([p, tips])[_KP_ORDER]
    bones = jnp.concatenate([p[1:] - p[_PARENTS[1:]], tips - p[_TIP_PARENTS]])
    return _Frames(axes, p[_DOF_JOINT], r[_KP_JOINT], kp_p, bones, p[0])


def _bone_scale(cfg, log_s, log_b):
    """Per-bone factors (24, B) in BONE_NAMES order from log s (B,) and log b (24, B) (internal order)."""
    if cfg.shape == "known":
        return jnp.ones(log_b.shape, log_s.dtype)
    if cfg.shape == "scale":
        return jnp.broadcast_to(jnp.exp(log_s)[None], log_b.shape)
    return jnp.exp(log_s[None] + log_b[_BONES_FROM_INTERNAL])


# ------------------------------------------------------------------------------------------
# Landmarks and their Jacobian


def _n_global(cfg) -> int:
    return (6 if cfg.root == "estimate" else 0) + (1 if cfg.shape in ("scale", "bones") else 0)


def _n_params(cfg) -> int:
    return N_DOF + (N_BONES if cfg.shape == "bones" else 0) + _n_global(cfg)


class _Jac(eqx.Module):
    """A landmark Jacobian by blocks: per finger its own parameters (angles, then its bones)
    (L_f, n_f, 3, B); the global ones (root, size) for every landmark (L, n_g, 3, B)."""

    local: list
    glob: Array | None


def _landmarks(fr: _Frames, lay: _Layout, o1, o2, beta, scale, want_jac: bool, cfg, gprime):
    """Landmarks (L, 3, B) in the layout's order and, if asked, their `_Jac`."""
    a, c = lay.anchors, lay.partners
    q1 = fr.kp_p[a] + _mv(fr.kp_r[a], o1[:, :, None] * scale)
    q2 = fr.kp_p[c] + _mv(fr.kp_r[c], o2[:, :, None] * scale)
    bt = beta[:, None, None]
    q = (1.0 - bt) * q1 + bt * q2
    if not want_jac:
        return q, None
    local = []
    for f in range(5):
        lo, hi = lay.slices[f]
        if lo == hi:
            local.append(None)
            continue
        dofs = _FINGER_DOFS[f]
        ax = fr.axes[dofs[0] : dofs[-1] + 1][None]
        org = fr.origins[dofs[0] : dofs[-1] + 1][None]
        b1 = (1.0 - beta[lo:hi])[:, None]
        m1 = jnp.asarray(_DOF_INCIDENCE[np.ix_(a[lo:hi], dofs)], q.dtype) * b1
        m2 = jnp.asarray(_DOF_INCIDENCE[np.ix_(c[lo:hi], dofs)], q.dtype) * (1.0 - b1)
        d = m1[..., None, None] * _cross(ax, q1[lo:hi, None] - org) + m2[..., None, None] * _cross(ax, q2[lo:hi, None] - org)
        blocks = [d * gprime[dofs[0] : dofs[-1] + 1][None, :, None]]
        if cfg.shape == "bones":
            bones = _FINGER_BONES[f]
            mb = jnp.asarray(_BONE_INCIDENCE[np.ix_(a[lo:hi], bones)], q.dtype) * b1 + jnp.asarray(
                _BONE_INCIDENCE[np.ix_(c[lo:hi], bones)], q.dtype
            ) * (1.0 - b1)
            blocks.append(mb[..., None, None] * fr.bones[bones][None])
        local.append(jnp.concatenate(blocks, 1) if len(blocks) > 1 else blocks[0])
    glob = []
    rel = q - fr.wrist[None]  # (L, 3, B)
    if cfg.root == "estimate":
        zero = jnp.zeros_like(rel[:, 0])
        r0, r1, r2 = rel[:, 0], rel[:, 1], rel[:, 2]
        # e_k × rel (the rotation increment about the wrist), then the translation (unit 0.1 m)
        glob += [jnp.stack([zero, -r2, r1], 1), jnp.stack([r2, zero, -r0], 1), jnp.stack([-r1, r0, zero], 1)]
        u = jnp.full_like(zero, TRANSLATION_UNIT)
        glob += [jnp.stack([u, zero, zero], 1), jnp.stack([zero, u, zero], 1), jnp.stack([zero, zero, u], 1)]
    if cfg.shape in ("scale", "bones"):
        glob.append(rel)
    return q, _Jac(local, jnp.stack(glob, 1) if glob else None)


def _project(cameras: Camera, q, want_jac: bool):
    """All views at once: pixels (C, L, 2, B), depth (C, L, B) and, if asked, the derivative of
    each landmark's pixels by its world position (C, L, 2, 3, B), from landmarks (L, 3, B)."""
    dtype = q.dtype
    tiny = jnp.finfo(dtype).tiny ** 0.5
    rot = cameras.world_to_camera[:, :3, :3].astype(dtype)
    t = cameras.world_to_camera[:, :3, 3].astype(dtype)
    f = cameras.intrinsics.astype(dtype)
    x = jnp.sum(rot[:, None, :, :, None] * q[None, :, None, :, :], axis=-2) + t[:, None, :, None]  # (C, L, 3, B)
    z = x[:, :, 2]
    zs = jnp.where(jnp.abs(z) > tiny, z, tiny)
    u, v = x[:, :, 0] / zs, x[:, :, 1] / zs
    fx, fy, cx, cy = (f[:, i, None, None] for i in range(4))
    uv = jnp.stack([fx * u + cx, fy * v + cy], 2)
    if not want_jac:
        return uv, z, None
    # d uv = (f / z) (dx − (x / z) dz), dx = R dq
    r = rot[:, None, :, :, None]  # (C, 1, 3, 3, 1)
    inv = (1.0 / zs)[:, :, None]
    du = fx[..., None] * inv * (r[:, :, 0] - u[:, :, None] * r[:, :, 2])
    dv = fy[..., None] * inv * (r[:, :, 1] - v[:, :, None] * r[:, :, 2])
    return uv, z, jnp.stack([du, dv], 2)


def _weighted_jt(m, j):
    """Σ_c m[l, a, c] j[l, n, c]: landmark 3x3 weights m (L, 3, 3, B) times rows j (L, n, 3, B)."""
    return jnp.sum(m[:, None] * j[:, :, None], axis=-2)


def _gram(a, mb):
    """Σ_{l, a} a[l, i, a] mb[l, j, a] -> (B, n_i, n_j): a batched product (XLA's reduction of
    the broadcast product over two non-minor axes is ten times slower)."""
    return jnp.einsum("liab,ljab->bij", a, mb)


def _normal(cfg, jac: _Jac, m, v, lay: _Layout):
    """Gauss-Newton matrix H (B, P, P) and gradient g (B, P) of landmark rows through their
    3-D Jacobian `jac`: ``H = Σ_l J_lᵀ M_l J_l``, ``g = Σ_l J_lᵀ v_l`` with each landmark's
    weight M_l (L, 3, 3, B) and weighted residual v_l (L, 3, B) (for pixels ``M = Σ_c w Pᵀ P``
    and ``v = Σ_c w Pᵀ e`` over the views, P the projection's derivative). By blocks: a finger's
    landmarks move its own parameters and the global ones only; the blocks are placed by one
    static gather (cheaper than updating a (B, P, P) array block by block, each update a copy)."""
    p, ng = _n_params(cfg), _n_global(cfg)
    g0 = p - ng
    nb = m.shape[-1]
    hidx, gidx = np.full((p, p), -1), np.full(p, -1)
    hs, gs = [], []
    count = {"h": 0, "g": 0}

    def place_h(block, rows, cols, transpose=False):
        n = block.shape[1] * block.shape[2]
        k = count["h"] + np.arange(n).reshape(block.shape[1:])
        hidx[np.ix_(rows, cols)] = k
        if transpose:
            hidx[np.ix_(cols, rows)] = k.T
        hs.append(block.reshape(nb, n))
        count["h"] += n

    def place_g(vec, rows):
        gidx[rows] = count["g"] + np.arange(len(rows))
        gs.append(vec)
        count["g"] += len(rows)

    glob = jac.glob
    mg = None if glob is None else _weighted_jt(m, glob)  # (L, n_g, 3, B)
    gcols = np.arange(g0, p)
    for f in range(5):
        lo, hi = lay.slices[f]
        jf = jac.local[f]
        if jf is None:
            continue
        cols = np.concatenate([np.arange(a, z) for a, z in _normal_columns(cfg, f)])
        mj = _weighted_jt(m[lo:hi], jf)
        place_h(_gram(jf, mj), cols, cols)
        place_g(jnp.einsum("liab,lab->bi", jf, v[lo:hi]), cols)
        if glob is not None:
            place_h(_gram(jf, mg[lo:hi]), cols, gcols, transpose=True)
    if glob is not None:
        place_h(_gram(glob, mg), gcols, gcols)
        place_g(jnp.einsum("liab,lab->bi", glob, v), gcols)
    dtype = m.dtype
    zero = jnp.zeros((nb, 1), dtype)
    hflat = jnp.concatenate(hs + [zero], 1)
    gflat = jnp.concatenate(gs + [zero], 1)
    h = hflat[:, np.where(hidx < 0, count["h"], hidx).reshape(-1)].reshape(nb, p, p)
    return h, gflat[:, np.where(gidx < 0, count["g"], gidx)]


def _normal_columns(cfg, f):
    """Where finger f's local parameters sit: its angles, then (bones) its bones."""
    dofs = _FINGER_DOFS[f]
    cols = [(int(dofs[0]), int(dofs[-1]) + 1)]
    if cfg.shape == "bones":
        start = N_DOF + sum(len(x) for x in _FINGER_BONES[:f])
        cols.append((start, start + len(_FINGER_BONES[f])))
    return cols


# ------------------------------------------------------------------------------------------
# One evaluation: cost, Gauss-Newton matrix and gradient, statistics for the noise level


class _State(eqx.Module):
    theta: Array  # (B, 25) [rad], inside the limits
    rot: Array  # (B, 3, 3)
    trans: Array  # (B, 3)
    log_s: Array  # (B,)
    log_b: Array  # (B, 24), internal (finger-grouped) order


class _Eval(eqx.Module):
    cost: Array  # (B,)
    data_cost: Array
    prior_cost: Array
    h2: Array  # (B, P, P) data parts
    h3: Array
    hp: Array  # prior part (with the known DOF's unit diagonal)
    g: Array  # (B, P)
    ss2: Array  # weighted sums of squared errors (relative units) and counts, (B,)
    n2: Array
    ss3: Array
    n3: Array
    robust2: Array | None  # (B, C, L), the convention's order
    robust3: Array | None  # (B, L)
    uv: Array | None  # (B, C, L, 2)
    depth: Array | None  # (B, C, L)
    q3: Array | None  # (B, L, 3)
    wrist: Array  # (B, 3)


class _Prepared(eqx.Module):
    """The observations in each convention's finger-sorted order with the frame minor, and the
    conventions' offsets in that order."""

    pixels: Array | None  # (C, L, 2, B)
    conf2: Array | None  # (C, L, B)
    noise2: Array | None
    points: Array | None  # (L, 3, B)
    conf3: Array | None  # (L, B)
    noise3: Array | None
    off2: tuple[Array, Array, Array] | None  # (o1, o2, beta)
    off3: tuple[Array, Array, Array] | None
    lay2: _Layout | None = eqx.field(static=True)
    lay3: _Layout | None = eqx.field(static=True)


def _prepare(hand: Hand, data: KeypointData) -> _Prepared:
    out = dict(pixels=None, conf2=None, noise2=None, points=None, conf3=None, noise3=None, off2=None, off3=None, lay2=None, lay3=None)
    if data.pixels is not None:
        lay = _Layout(data.conv2)
        o1, o2 = data.model2[:2] if data.model2 is not None else data.conv2.local_offsets(hand.skeleton)
        out.update(
            pixels=jnp.transpose(data.pixels[:, :, lay.order], (1, 2, 3, 0)),
            conf2=jnp.transpose(data.conf2[:, :, lay.order], (1, 2, 0)),
            noise2=jnp.transpose(data.noise2[:, :, lay.order], (1, 2, 0)),
            off2=(o1[lay.order], o2[lay.order], jnp.asarray(data.conv2.blend, o1.dtype)[lay.order]),
            lay2=lay,
        )
    if data.points is not None:
        lay = _Layout(data.conv3)
        o1, o2 = data.model3[:2] if data.model3 is not None else data.conv3.local_offsets(hand.skeleton)
        out.update(
            points=jnp.transpose(data.points[:, lay.order], (1, 2, 0)),
            conf3=data.conf3[:, lay.order].T,
            noise3=data.noise3[:, lay.order].T,
            off3=(o1[lay.order], o2[lay.order], jnp.asarray(data.conv3.blend, o1.dtype)[lay.order]),
            lay3=lay,
        )
    return _Prepared(**out)


def _loss(cfg, prm):
    return prm.loss if cfg.loss is None else loss_index(cfg.loss)


def _prior_cost(energy, e_min, temp, nu, d):
    """The posture prior's cost per frame and its weight on the Gaussian's gradient and
    Gauss-Newton block: ``E(θ)/T`` for ``ν = ∞``, else the multivariate Student-t with ν degrees
    of freedom and the Gaussian's mean and scale matrix over the `d` unknown angles,
    ``(ν + d)/2 · log(1 + m²/ν) + E_min/T`` with ``m² = 2 (E(θ) − E_min)/T``. Its weight
    ``(ν + d)/(ν + m²)`` (iteratively reweighted, as the robust loss) exceeds 1 in the prior's
    bulk (m² < d: the t is more peaked) and fades for postures far from it. Both share the
    reference ``E_min/T`` (the cost at the prior's mean)."""
    gauss = energy / temp
    finite = jnp.isfinite(nu)
    nu_ = jnp.where(finite, nu, 1.0)
    m2 = jnp.maximum(2.0 * (energy - e_min) / temp, 0.0)
    student = 0.5 * (nu_ + d) * jnp.log1p(m2 / nu_) + e_min / temp
    cost = jnp.where(finite & jnp.isfinite(temp), student, gauss)
    weight = jnp.where(finite, (nu_ + d) / (nu_ + m2), 1.0)
    return cost, weight


def _evaluate(state: _State, hand, data: KeypointData, pd: _Prepared, cfg, prm, consts, sigma2, sigma3, want_jac=True) -> _Eval:
    lower, upper, known, kv, hprior, bprior, e_min = consts
    dtype = state.theta.dtype
    theta = jnp.where(known, kv, state.theta)
    gprime = jnp.where(known, 0.0, 1.0).astype(dtype)  # known angles' columns vanish
    scales = _bone_scale(cfg, state.log_s, state.log_b.T)
    fr = _frames(hand, theta.T, jnp.transpose(state.rot, (1, 2, 0)), state.trans.T, scales)
    size = jnp.exp(state.log_s) if cfg.shape != "known" else jnp.ones_like(state.log_s)
    b = theta.shape[0]
    p = _n_params(cfg)
    data_cost = jnp.zeros(b, dtype)
    out = {}
    zero_b = jnp.zeros(b, dtype)
    ss2 = n2 = ss3 = n3 = zero_b
    h2 = h3 = jnp.zeros((b, p, p), dtype)
    g = jnp.zeros((b, p), dtype)
    if data.pixels is not None:
        lay = pd.lay2
        q, jac = _landmarks(fr, lay, *pd.off2, size, want_jac, cfg, gprime.T)  # pyright: ignore[reportCallIssue]  (_prepare sets off2 with pixels)
        uv, z, dproj = _project(data.cameras, q, want_jac)  # (C, L, 2, B), (C, L, 2, 3, B)
        err = uv - pd.pixels
        lev = sigma2 * pd.noise2  # (C, L, B)
        e2 = jnp.sum(err**2, 2)
        sq = pd.conf2 * e2 / lev**2
        rho, rw = rho_and_weight(_loss(cfg, prm), sq, prm.robust_scale)
        data_cost = data_cost + 0.5 * data.weight2 * jnp.sum(rho, axis=(0, 1))
        ss2 = jnp.sum(rw * pd.conf2 * e2 / pd.noise2**2, axis=(0, 1))
        n2 = 2.0 * jnp.sum(rw * (pd.conf2 > 0), axis=(0, 1))
        if want_jac:
            wrow = data.weight2 * rw * pd.conf2 / lev**2  # (C, L, B): each row's weight, its scale squared
            m = jnp.sum(wrow[:, :, None, None] * jnp.sum(dproj[:, :, :, :, None] * dproj[:, :, :, None, :], axis=2), axis=0)
            v = jnp.sum((wrow[:, :, None, None] * dproj * err[:, :, :, None]).sum(axis=2), axis=0)  # (L, 3, B)
            h2, g2 = _normal(cfg, jac, m, v, lay)
            g = g + g2
        # per-landmark outputs, batch leading, the convention's order
        inv = lay.inverse
        out.update(
            robust2=jnp.transpose(rw, (2, 0, 1))[:, :, inv],
            uv=jnp.transpose(uv, (3, 0, 1, 2))[:, :, inv],
            depth=jnp.transpose(z, (2, 0, 1))[:, :, inv],
        )
    if data.points is not None:
        lay = pd.lay3
        q, jac = _landmarks(fr, lay, *pd.off3, size, want_jac, cfg, gprime.T)  # pyright: ignore[reportCallIssue]  (_prepare sets off3 with points)
        err = q - pd.points  # (L, 3, B)
        lev = sigma3 * pd.noise3
        e2 = jnp.sum(err**2, 1)
        sq = pd.conf3 * e2 / lev**2
        rho, rw = rho_and_weight(_loss(cfg, prm), sq, prm.robust_scale)
        data_cost = data_cost + 0.5 * data.weight3 * jnp.sum(rho, axis=0)
        ss3 = jnp.sum(rw * pd.conf3 * e2 / pd.noise3**2, axis=0)
        n3 = 3.0 * jnp.sum(rw * (pd.conf3 > 0), axis=0)
        if want_jac:
            wrow = data.weight3 * rw * pd.conf3 / lev**2  # (L, B)
            m = wrow[:, None, None] * jnp.eye(3, dtype=dtype)[None, :, :, None]
            h3, g3 = _normal(cfg, jac, m, wrow[:, None] * err, lay)
            g = g + g3
        out.update(robust3=rw.T[:, lay.inverse], q3=jnp.transpose(q, (2, 0, 1))[:, lay.inverse])
    # the prior: E(θ)/T, and the size and bone priors
    temp = prm.temperature
    energy = total_energy(hand.dynamics, theta)
    prior_cost, wprior = _prior_cost(energy, e_min, temp, prm.prior_dof, jnp.sum(gprime, -1))
    hp = jnp.zeros((b, p, p), dtype)
    if want_jac:
        grad_theta = wprior[:, None] * (theta @ hprior - bprior) / temp
        block = wprior[:, None, None] * gprime[:, :, None] * hprior[None] * gprime[:, None, :] / temp
        block = block + jnp.eye(N_DOF, dtype=dtype) * known[:, None, :]
        hp = jnp.pad(block, ((0, 0), (0, p - N_DOF), (0, p - N_DOF)))
        g = g + jnp.pad(gprime * grad_theta, ((0, 0), (0, p - N_DOF)))
    diag, grad = [jnp.zeros((b, N_DOF), dtype)], [jnp.zeros((b, N_DOF), dtype)]
    if cfg.shape == "bones":
        prior_cost = prior_cost + 0.5 * jnp.sum((state.log_b / prm.bone_sigma) ** 2, -1)
        diag.append(jnp.full((b, N_BONES), 1.0 / prm.bone_sigma**2, dtype))
        grad.append(state.log_b / prm.bone_sigma**2)
    if cfg.root == "estimate":
        diag.append(jnp.zeros((b, 6), dtype))
        grad.append(jnp.zeros((b, 6), dtype))
    if cfg.shape in ("scale", "bones"):
        prior_cost = prior_cost + 0.5 * (state.log_s / prm.size_sigma) ** 2
        diag.append(jnp.full((b, 1), 1.0 / prm.size_sigma**2, dtype))
        grad.append(state.log_s[:, None] / prm.size_sigma**2)
    if want_jac and cfg.shape != "known":
        hp = hp + jnp.concatenate(diag, -1)[:, :, None] * jnp.eye(p, dtype=dtype)
        g = g + jnp.concatenate(grad, -1)
    return _Eval(
        cost=data_cost + prior_cost,
        data_cost=data_cost,
        prior_cost=prior_cost,
        h2=h2,
        h3=h3,
        hp=hp,
        g=g,
        ss2=ss2,
        n2=n2,
        ss3=ss3,
        n3=n3,
        robust2=out.get("robust2"),
        robust3=out.get("robust3"),
        uv=out.get("uv"),
        depth=out.get("depth"),
        q3=out.get("q3"),
        wrist=fr.wrist.T,
    )


def _apply_step(state: _State, step, wrist, cfg, lower, upper) -> _State:
    u = jnp.clip(state.theta + step[:, :N_DOF], lower, upper)  # the box of the joint limits
    rot, trans, log_s, log_b = state.rot, state.trans, state.log_s, state.log_b
    k = N_DOF
    if cfg.shape == "bones":
        log_b = log_b + step[:, k : k + N_BONES]
        k += N_BONES
    if cfg.root == "estimate":
        r = so3_exp(step[:, k : k + 3])
        rot = r @ rot
        trans = jnp.einsum("bij,bj->bi", r, trans - wrist) + wrist + TRANSLATION_UNIT * step[:, k + 3 : k + 6]
        k += 6
    if cfg.shape in ("scale", "bones"):
        log_s = log_s + step[:, k]
    return _State(u, rot, trans, log_s, log_b)


def _where(mask, a, b):
    """Per-frame select of two pytrees (mask (B,))."""
    return jax.tree_util.tree_map(lambda x, y: jnp.where(mask.reshape(mask.shape + (1,) * (x.ndim - 1)), x, y), a, b)


# ------------------------------------------------------------------------------------------
# The closed-form start of the root (and size)


def _initial_root(hand, data: KeypointData, pd: _Prepared, cfg, theta0):
    """Root (B, 3, 3), (B, 3), log size (B,), PnP candidates' RMS (B, 2) and the number of
    points the start used (B,). The model's landmarks are taken at the rest posture: the palm
    keypoints that carry the start barely move with the angles."""
    b = theta0.shape[0]
    dtype = theta0.dtype
    nan2 = jnp.full((b, 2), jnp.nan, dtype)
    rest_w = hand.skeleton.offsets[0].astype(dtype)
    if data.points is not None:
        rest = data.model3[2] if data.model3 is not None else data.conv3.rest_landmarks(hand.skeleton)
        model = jnp.broadcast_to(jnp.asarray(rest, dtype), data.points.shape)
        vis = (data.conf3 > 0).astype(dtype)
        palm = jnp.asarray(data.conv3.palm, dtype)[None] * vis
        w = jnp.where(jnp.sum(palm, -1, keepdims=True) >= 3, palm, vis)
        rot, t, s = kabsch(model, data.points, w, with_scale=cfg.shape != "known")
        s = jnp.clip(jnp.where(jnp.isfinite(s), s, 1.0), 0.6, 1.6)
        wrist = jnp.einsum("bij,j->bi", rot, rest_w)
        # the model scales about its wrist: q = R (w + s (p − w)) + t'
        t = t - (1.0 - s)[:, None] * wrist
        n = jnp.sum(w, -1)
        return _or_fallback(n >= 3, rot, t, jnp.log(s), data) + (nan2, n)
    rest = data.model2[2] if data.model2 is not None else data.conv2.rest_landmarks(hand.skeleton)
    model = jnp.broadcast_to(jnp.asarray(rest, dtype), data.pixels.shape[:1] + data.pixels.shape[2:3] + (3,))
    vis = (data.conf2 > 0).astype(dtype)  # (B, C, L)
    palm = jnp.asarray(data.conv2.palm, dtype)[None, None] * vis
    view = jnp.argmax(jnp.sum(palm, -1) + 1e-3 * jnp.sum(vis, -1), axis=-1)  # (B,)
    pix = jnp.take_along_axis(data.pixels, view[:, None, None, None], 1)[:, 0]
    pv = jnp.take_along_axis(palm, view[:, None, None], 1)[:, 0]
    vv = jnp.take_along_axis(vis, view[:, None, None], 1)[:, 0]
    w = jnp.where(jnp.sum(pv, -1, keepdims=True) >= 4, pv, vv)
    pix = jnp.where(w[..., None] > 0, pix, 0.0)
    intr = data.cameras.intrinsics.astype(dtype)[view]
    plane = _start_plane(model, w, None if data.model2 is None else data.model2[3])
    # no refinement here: the fit that follows refines the root with everything else
    r_hc, t_hc, rms = solve_pnp(model, pix, intr, w, refine_steps=0, plane=plane)
    c2w = rigid_inverse(data.cameras.world_to_camera.astype(dtype))[view]
    rot = c2w[:, :3, :3] @ r_hc
    t = jnp.einsum("bij,bj->bi", c2w[:, :3, :3], t_hc) + c2w[:, :3, 3]
    n = jnp.sum(w, -1)
    return _or_fallback(n >= 4, rot, t, jnp.zeros(b, dtype), data) + (rms, n)


PLANE_SPAN = 0.2
"""The start's PnP takes the plane of the landmarks it uses where their second principal axis is
at least this fraction of their first (RMS), else the model's palm plane (`_start_plane`)."""


def _start_plane(model, w, palm_plane):
    """The plane (centre (B, 3), basis (B, 3, 3), normal last) of the start's PnP: the weighted
    PCA of the points it uses (weights `w` (B, L)), or `palm_plane` (the plane of every palm
    landmark at rest) where those points lie along a line (a straight finger), which has none.

    The palm plane is wrong for a part of the palm: the wrist and the bases of the four
    metacarpals lie in a plane of their own, off the plane of all ten palm keypoints (the
    thumb's CMC and the MCPs among them), and the first-order map onto the latter started the
    root 62 deg off, on the other side of the planar two-fold ambiguity, where the fit stayed."""
    ws = w / jnp.maximum(jnp.sum(w, -1, keepdims=True), jnp.finfo(model.dtype).tiny)
    centre = jnp.sum(ws[..., None] * model, -2)
    d = model - centre[..., None, :]
    lam, axes = jnp.linalg.eigh(jnp.einsum("...n,...ni,...nj->...ij", ws, d, d))  # ascending: the normal first
    basis = jnp.stack([axes[..., :, 2], axes[..., :, 1], jnp.cross(axes[..., :, 2], axes[..., :, 1])], -1)
    if palm_plane is None:
        return centre, basis
    flat = lam[..., 1] > PLANE_SPAN**2 * lam[..., 2]
    return (jnp.where(flat[..., None], centre, palm_plane[0]), jnp.where(flat[..., None, None], basis, palm_plane[1]))


def _or_fallback(ok, rot, t, log_s, data: KeypointData):
    """The closed-form start where it is determined (`ok`, (B,)), else `data.root` (the caller
    reports such frames; their fit must not turn into NaN)."""
    good = ok & jnp.all(jnp.isfinite(rot), axis=(-2, -1)) & jnp.all(jnp.isfinite(t), -1) & jnp.isfinite(log_s)
    rot = jnp.where(good[:, None, None], rot, data.root[:, :3, :3].astype(rot.dtype))
    t = jnp.where(good[:, None], t, data.root[:, :3, 3].astype(t.dtype))
    return rot, t, jnp.where(good, log_s, 0.0)


# ------------------------------------------------------------------------------------------
# The solve


def _take_frames(frames, idx):
    """The (data, prepared data, known mask, known values) of frames `idx` (K,): data and masks
    hold the frame first, the prepared arrays last."""
    data, pd, known, kv = frames
    first = lambda x: None if x is None else x[idx]
    last = lambda x: None if x is None else jnp.take(x, idx, axis=-1)
    data = dataclasses.replace(data, **{f: first(getattr(data, f)) for f in _FRAME_FIELDS})
    pd = dataclasses.replace(pd, **{f: last(getattr(pd, f)) for f in ("pixels", "conf2", "noise2", "points", "conf3", "noise3")})
    return data, pd, known[idx], kv[idx]


def _spread(x, w):
    """RMS distance [px or m] of the weighted points from their centroid, per frame."""
    axes = tuple(range(1, w.ndim))
    ws = jnp.sum(w, axis=axes)
    mu = jnp.sum(w[..., None] * x, axis=axes) / jnp.maximum(ws, 1e-30)[:, None]
    d2 = jnp.sum((x - mu.reshape(mu.shape[:1] + (1,) * (x.ndim - 2) + (x.shape[-1],))) ** 2, -1)
    return jnp.sqrt(jnp.sum(w * d2, axis=axes) / jnp.maximum(ws, 1e-30))


def solve_keypoints(hand: Hand, data: KeypointData, cfg: KeypointFitConfig, prm: KeypointFitParams) -> KeypointSolution:
    """Fit B frames of keypoints (see the module docstring). Traceable; `fit_pose` jits it."""
    dtype = data.init.dtype
    b = data.init.shape[0]
    lower, upper = joint_bounds(hand, dtype)
    known = data.known_mask
    kv = data.known_values.astype(dtype)
    dyn = hand.dynamics
    hprior = dyn.hessian().astype(dtype)
    bprior = dyn.rhs(jnp.zeros(N_DOF, dtype)).astype(dtype)
    e_min = total_energy(dyn, spd_solve(hprior, bprior))  # the energy at the prior's mean
    pd = _prepare(hand, data)
    if data.start_input is None:
        init = data.init.astype(dtype)
    else:  # the prior's completion of the known angles under the start's inputs, in this program
        tau = jnp.broadcast_to(data.start_input.astype(dtype), known.shape)
        with deferred_checks():  # its inputs were checked on the host; a host callback would keep the program from being stored
            init = complete_posture(dyn, known, kv, tau, limits=hand.limits).astype(dtype)
    theta0 = jnp.where(known, kv, init)
    u0 = jnp.clip(theta0, lower, upper)
    if cfg.root == "estimate":
        rot0, t0, log_s0, init_rms, n_start = _initial_root(hand, data, pd, cfg, theta0)
        rot0, t0, log_s0 = jax.lax.stop_gradient((rot0, t0, log_s0))
    else:
        rot0, t0 = data.root[:, :3, :3].astype(dtype), data.root[:, :3, 3].astype(dtype)
        log_s0 = jnp.zeros(b, dtype)
        init_rms = jnp.full((b, 2), jnp.nan, dtype)
        n_start = jnp.zeros(b, dtype)
    if cfg.shape == "known":
        log_s0 = jnp.zeros(b, dtype)
    state0 = _State(u0, rot0, t0, log_s0, jnp.zeros((b, N_BONES), dtype))
    # the noise levels' weak prior: 3% of the landmarks' spread
    sig2_0 = jnp.ones(b, dtype)
    sig3_0 = jnp.ones(b, dtype)
    if data.pixels is not None and cfg.estimate_noise2:
        w = (data.conf2 > 0).astype(dtype)
        sig2_0 = jnp.maximum(NOISE_PRIOR_FRACTION * _spread(data.pixels, w), 1e-3)
    if data.points is not None and cfg.estimate_noise3:
        w = (data.conf3 > 0).astype(dtype)
        sig3_0 = jnp.maximum(NOISE_PRIOR_FRACTION * _spread(data.points, w), 1e-6)
    p = _n_params(cfg)
    rtol = jnp.maximum(prm.rtol, 100 * jnp.finfo(dtype).eps)
    xtol = jnp.maximum(prm.xtol, jnp.sqrt(jnp.finfo(dtype).eps))
    eye_p = jnp.eye(p, dtype=dtype)

    # what evaluations need of each frame (`_take_frames` picks a sub-batch of it)
    frames0 = (data, pd, known, kv)

    def evaluate(frames, state, s2, s3, wide=False):
        fdata, fpd, fknown, fkv = frames
        scaled = eqx.tree_at(lambda q: q.robust_scale, prm, prm.robust_scale * jnp.where(wide, WIDE_SCALE, 1.0).astype(dtype))
        return _evaluate(state, hand, fdata, fpd, cfg, scaled, (lower, upper, fknown, fkv, hprior, bprior, e_min), s2, s3)

    def newton_step(ev, lam, theta):
        """The damped Gauss-Newton step with the angles on a limit whose gradient points out
        of the box held (an active set: the projected step then meets the bound exactly)."""
        nb = theta.shape[0]
        h = ev.h2 + ev.h3 + ev.hp
        g_ang = ev.g[:, :N_DOF]
        active = ((theta <= lower) & (g_ang > 0)) | ((theta >= upper) & (g_ang < 0))
        m = jnp.concatenate([(~active).astype(dtype), jnp.ones((nb, p - N_DOF), dtype)], -1)
        h = h * m[:, :, None] * m[:, None, :] + (1.0 - m)[:, :, None] * eye_p
        g = ev.g * m
        diag = jnp.diagonal(h, axis1=-2, axis2=-1)
        floor = 1e-9 * jnp.maximum(jnp.mean(diag, -1, keepdims=True), 1e-30)
        a = h + (lam[:, None] * (diag + floor))[..., None] * eye_p + floor[..., None] * eye_p
        chol = jnp.linalg.cholesky(a)
        step = -jsl.cho_solve((chol, True), g[..., None])[..., 0]
        step = jnp.where(jnp.isfinite(step), step, 0.0)
        pred = -(jnp.sum(g * step, -1) + 0.5 * jnp.einsum("bp,bpq,bq->b", step, h, step))
        return step, pred

    def lm_iteration(frames, s2, s3, wide, c, active):
        """One Levenberg-Marquardt iteration of the frames of `c` (state, evaluation, trial,
        predicted decrease, lambda, nu, steps, done, iterations); frames not `active` keep
        their state, evaluation, counts and flags."""
        state, ev, trial, pred, lam, nu, steps, done, iters = c
        ev_t = evaluate(frames, trial, s2, s3, wide)
        live = active & ~done
        first = ~jnp.isfinite(ev.cost)
        gain = (ev.cost - ev_t.cost) / jnp.maximum(pred, jnp.finfo(dtype).tiny)
        accept = live & jnp.isfinite(ev_t.cost) & (ev_t.cost < ev.cost)
        state = _where(accept, trial, state)
        ev = _where(accept, ev_t, ev)
        lam = jnp.where(first, lam, jnp.where(accept, lam * jnp.where(gain > 0.75, 0.1, jnp.where(gain > 0.25, 1.0, 2.0)), lam * 10.0))
        nu = jnp.where(accept | first, 2.0, 2.0 * nu)
        lam = jnp.clip(lam, 1e-12, 1e16)
        new_step, new_pred = newton_step(ev, lam, state.theta)
        # converged: the model predicts no useful decrease, or the step is below xtol
        small = (new_pred <= jnp.maximum(rtol * jnp.abs(ev.cost), prm.atol)) | (jnp.max(jnp.abs(new_step), -1) <= xtol)
        stalled = (lam >= 1e16) | (new_pred <= 0)
        steps = steps + (live & ~first).astype(dtype)
        done = done | (active & (small | stalled | (first & ~jnp.isfinite(ev.cost))))
        trial = _apply_step(state, new_step, ev.wrist, cfg, lower, upper)
        return state, ev, trial, new_pred, lam, nu, steps, done, iters + active

    # the loop runs `slots` frames at a time: each iteration takes the first unfinished frames,
    # so a frame that finishes makes room for the next one, and the slow frames of a round hold
    # up only a loop of `slots` frames, not the whole batch (one compiled loop body)
    slots = min(b, cfg.loop_frames)

    def run_round(carry, wide):
        state, ev, s2, s3, steps, _, _, _ = carry
        # a frame's first iteration evaluates `state` itself and accepts it (cost = inf)
        ev = eqx.tree_at(lambda e: e.cost, ev, jnp.full(b, jnp.inf, dtype))
        zero = jnp.zeros(b, dtype)
        init = (state, ev, state, zero, jnp.full(b, 1e-3, dtype), jnp.full(b, 2.0, dtype), steps, jnp.zeros(b, bool), jnp.zeros(b, jnp.int32))
        finished = lambda c: c[7] | (c[8] >= prm.max_steps + 1)

        def body(c):
            if slots == b:
                return lm_iteration(frames0, s2, s3, wide, c, ~finished(c))
            idx = jnp.nonzero(~finished(c), size=slots, fill_value=b)[0]  # b: an empty slot
            take = jnp.minimum(idx, b - 1)
            sub = jax.tree_util.tree_map(lambda x: x[take], c)
            sub = lm_iteration(_take_frames(frames0, take), s2[take], s3[take], wide, sub, idx < b)
            return jax.tree_util.tree_map(lambda x, y: x.at[idx].set(y, mode="drop"), c, sub)

        state, ev, _, _, _, _, steps, done, _ = jax.lax.while_loop(lambda c: ~jnp.all(finished(c)), body, init)
        # re-estimate the noise levels from the weighted residuals (not after the wide round,
        # whose weights still count the outliers in)
        s2_in, s3_in = s2, s3
        h = ev.h2 + ev.h3 + ev.hp
        chol = jnp.linalg.cholesky(h + 1e-12 * eye_p)
        if data.pixels is not None and cfg.estimate_noise2:
            peff = jnp.trace(jsl.cho_solve((chol, True), ev.h2), axis1=-2, axis2=-1)
            var = (ev.ss2 + NOISE_PRIOR_COUNT * sig2_0**2) / (jnp.maximum(ev.n2 - peff, 0.0) + NOISE_PRIOR_COUNT)
            s2 = jnp.maximum(jnp.sqrt(jnp.where(jnp.isfinite(var), var, sig2_0**2)), 1e-3 * sig2_0)
        if data.points is not None and cfg.estimate_noise3:
            peff = jnp.trace(jsl.cho_solve((chol, True), ev.h3), axis1=-2, axis2=-1)
            var = (ev.ss3 + NOISE_PRIOR_COUNT * sig3_0**2) / (jnp.maximum(ev.n3 - peff, 0.0) + NOISE_PRIOR_COUNT)
            s3 = jnp.maximum(jnp.sqrt(jnp.where(jnp.isfinite(var), var, sig3_0**2)), 1e-3 * sig3_0)
        s2, s3 = jnp.where(wide, s2_in, s2), jnp.where(wide, s3_in, s3)
        return state, ev, s2, s3, steps, done & jnp.isfinite(ev.cost), s2_in, s3_in

    ev0 = jax.tree_util.tree_map(lambda x: jnp.zeros(x.shape, x.dtype), jax.eval_shape(evaluate, frames0, state0, sig2_0, sig3_0))
    carry = (state0, ev0, sig2_0, sig3_0, jnp.zeros(b, dtype), jnp.zeros(b, bool), sig2_0, sig3_0)
    rounds = prm.rounds if (cfg.estimate_noise2 or cfg.estimate_noise3) else 1
    # a first round with a wide loss (graduated non-convexity): from the relaxed start a whole
    # finger may lie many noise levels off, and the robust loss would reject it as an outlier
    # (the prior then holds it at its mean); the wide round brings it in. The last round solves
    # at the final noise levels; the levels it re-estimates are reported.
    state, ev, s2, s3, steps, conv, s2_used, s3_used = jax.lax.fori_loop(0, rounds + 1, lambda i, c: run_round(c, i == 0), carry)
    theta = jnp.where(known, kv, state.theta)
    log_bones = state.log_b[:, _BONES_FROM_INTERNAL]
    # the last evaluation's data parts were weighed at the noise levels the round solved at: move
    # them to the re-estimated ones reported
    h_post = ev.h2 * ((s2_used / s2) ** 2)[:, None, None] + ev.h3 * ((s3_used / s3) ** 2)[:, None, None] + ev.hp
    return KeypointSolution(
        theta=theta,
        root=rigid_matrix(state.rot, state.trans),
        log_scale=state.log_s,
        log_bones=log_bones,
        noise2=s2,
        noise3=s3,
        robust2=ev.robust2,
        robust3=ev.robust3,
        uv=ev.uv,
        depth=ev.depth,
        landmarks3=ev.q3,
        cost=ev.cost,
        data_cost=ev.data_cost,
        prior_cost=ev.prior_cost,
        steps=steps,
        converged=conv,
        init_rms=init_rms,
        n_start_points=n_start,
        posterior_h=h_post,
    )


def posterior_spread(h, known, *, root: str, shape: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """The Laplace approximation of the posterior about a fit, on the host: the inverse of its
    Gauss-Newton matrix `h` (B, P, P) (`KeypointSolution.posterior_h`: data, robust weights and
    noise levels as fitted, plus the prior) gives each angle's standard deviation (B, 25) [rad]
    (0 for the `known` (B, 25) angles), the root rotation's covariance (B, 3, 3) [rad²] about the
    world axes, and the log size's standard deviation (B,); None where not estimated (`root`,
    `shape`: the fit's `KeypointFitConfig` choices). A frame whose matrix is not finite or
    cannot be inverted gets NaN. (NumPy's batched inverse: about 25 ms for a thousand frames,
    outside the compiled solve.)"""
    h = np.asarray(h, np.float64)
    floor = 1e-12 * np.mean(np.abs(np.diagonal(h, axis1=-2, axis2=-1)), -1)[:, None, None]
    a = h + floor * np.eye(h.shape[-1])
    ok = np.all(np.isfinite(a), axis=(-2, -1))
    a = np.where(ok[:, None, None], a, np.eye(h.shape[-1]))
    try:
        cov = np.linalg.inv(a)
    except np.linalg.LinAlgError:  # one singular frame: invert them one by one
        cov = np.stack([_inverse_or_nan(x) for x in a])
    cov = np.where(ok[:, None, None], cov, np.nan)
    var = np.diagonal(cov, axis1=-2, axis2=-1)
    theta_sd = np.where(np.asarray(known, bool), 0.0, np.sqrt(np.maximum(var[:, :N_DOF], 0.0)))
    k = N_DOF + (N_BONES if shape == "bones" else 0)
    root_cov = cov[:, k : k + 3, k : k + 3] if root == "estimate" else None
    k += 6 if root == "estimate" else 0
    log_scale_sd = np.sqrt(np.maximum(var[:, k], 0.0)) if shape in ("scale", "bones") else None
    return theta_sd, root_cov, log_scale_sd


def _inverse_or_nan(a: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(a)
    except np.linalg.LinAlgError:
        return np.full_like(a, np.nan)
