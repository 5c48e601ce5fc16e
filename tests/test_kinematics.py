import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand as jh
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.skeleton import WEBXR_JOINT_NAMES, default_data_path, webxr_joint_frames
from reference import forward_kinematics_np


@pytest.fixture(scope="module")
def skel():
    return jh.default_skeleton()


def _ref(skel, theta):
    return forward_kinematics_np(skel.offsets, skel.rest_rotations, skel.tip_offsets, theta, skel.abduction_sign)


@pytest.mark.parametrize("side", ["right", "left"])
def test_against_numpy_reference_on_random_postures(skel, side):
    if side == "left":
        skel = skel.mirrored()
    rng = np.random.default_rng(1)
    thetas = rng.uniform(-1.2, 1.2, (6, 25))
    fk = jh.forward_kinematics(skel, jnp.asarray(thetas))
    for i, theta in enumerate(thetas):
        world, tips = _ref(skel, theta)
        np.testing.assert_allclose(np.asarray(fk.transforms[i]), world, atol=1e-13)
        np.testing.assert_allclose(np.asarray(fk.tips[i]), tips, atol=1e-13)


def test_rest_pose_reproduces_webxr_joint_positions(skel):
    """The file's joints exactly (its tips lie farther along their bones: test_fingertips.py)."""
    frames = webxr_joint_frames(default_data_path("right.glb"))
    joints = [k for k, n in enumerate(WEBXR_JOINT_NAMES) if not n.endswith("tip")]
    expected = np.array([frames[WEBXR_JOINT_NAMES[k]][:3, 3] for k in joints])
    got = np.asarray(jh.forward_kinematics(skel, jnp.zeros(25)).keypoints)[joints]
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_positive_flexion_closes_the_hand_and_abduction_is_ulnar(skel):
    rest = jh.forward_kinematics(skel, jnp.zeros(25))
    palmar = np.asarray(rest.transforms[0, :3, 2])
    ulnar = np.asarray(rest.tips[4] - rest.tips[1])
    for f, finger in enumerate("IMRL", start=1):
        for joint in (2, 3, 4):
            theta = jnp.zeros(25).at[jh.dof_index(finger, joint, "x")].set(0.4)
            moved = np.asarray(jh.forward_kinematics(skel, theta).tips[f] - rest.tips[f])
            assert moved @ palmar > 0, (finger, joint)
        theta = jnp.zeros(25).at[jh.dof_index(finger, 2, "z")].set(0.2)
        assert np.asarray(jh.forward_kinematics(skel, theta).tips[f] - rest.tips[f]) @ ulnar > 0


def test_batch_shapes_and_root(skel):
    theta = jnp.zeros((2, 3, 25))
    fk = jh.forward_kinematics(skel, theta)
    assert fk.transforms.shape == (2, 3, 20, 4, 4) and fk.tips.shape == (2, 3, 5, 3)
    assert fk.keypoints.shape == (2, 3, 25, 3)
    root = np.eye(4)
    root[:3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    root[:3, 3] = [0.1, 0.2, 0.3]
    moved = jh.forward_kinematics(skel, theta[0, 0], jnp.asarray(root))
    base = jh.forward_kinematics(skel, theta[0, 0])
    np.testing.assert_allclose(np.asarray(moved.transforms), root @ np.asarray(base.transforms), atol=1e-14)


def test_batches_of_skeletons_roots_and_postures_broadcast(skel):
    """A batch of skeletons (`with_bone_scales` of (2, 3, 24) factors, like a batched fit's
    `PoseFit.skeleton`) and one posture under several roots, against one hand at a time; batch
    axes that do not broadcast are named (both raised JAX's broadcasting error before)."""
    from jaxhand.kinematics import skinning_transforms
    from jaxhand.skeleton import N_BONES

    rng = np.random.default_rng(5)
    factors = rng.uniform(0.85, 1.15, (2, 3, N_BONES))
    thetas = rng.uniform(-0.6, 0.6, (2, 3, 25))
    roots = np.broadcast_to(np.eye(4), (3, 4, 4)).copy()
    roots[:, :3, 3] = rng.normal(size=(3, 3))
    batch = skel.with_bone_scales(factors)
    for theta, root in ((thetas, None), (thetas[0, 0], None), (thetas, roots), (thetas[0, 0], roots)):
        fk = jh.forward_kinematics(batch, jnp.asarray(theta), None if root is None else jnp.asarray(root))
        assert fk.keypoints.shape == (2, 3, 25, 3)
        for i, j in np.ndindex(2, 3):
            one = jh.forward_kinematics(
                skel.with_bone_scales(factors[i, j]), jnp.asarray(theta if theta.ndim == 1 else theta[i, j]),
                None if root is None else jnp.asarray(root[j]),
            )
            np.testing.assert_allclose(np.asarray(fk.transforms[i, j]), np.asarray(one.transforms), atol=1e-14)
            np.testing.assert_allclose(np.asarray(fk.tips[i, j]), np.asarray(one.tips), atol=1e-14)
    several = jh.forward_kinematics(skel, jnp.asarray(thetas[0, 0]), jnp.asarray(roots))
    assert several.tips.shape == (3, 5, 3)
    last = jh.forward_kinematics(skel, jnp.asarray(thetas[0, 0]), jnp.asarray(roots[2]))
    np.testing.assert_allclose(np.asarray(several.tips[2]), np.asarray(last.tips), atol=1e-14)
    assert skinning_transforms(batch, jnp.zeros(25)).shape == (2, 3, 20, 4, 4)
    with pytest.raises(ValueError, match=r"batch axes of theta, root and the skeleton's leaves must broadcast, got theta \(2,\), root \(3,\)"):
        jh.forward_kinematics(skel, jnp.zeros((2, 25)), jnp.asarray(roots))
    with pytest.raises(ValueError, match=r"skeleton.offsets \(2, 3\)"):
        jh.forward_kinematics(batch, jnp.zeros((4, 25)))


def test_skinning_transforms_are_identity_at_rest(skel):
    t = jh.kinematics.skinning_transforms(skel, jnp.zeros(25))
    np.testing.assert_allclose(np.asarray(t), np.broadcast_to(np.eye(4), (20, 4, 4)), atol=1e-14)


def test_jit_vmap_agree(skel):
    theta = jnp.asarray(np.random.default_rng(2).normal(size=(4, 25)))
    a = jax.jit(jh.forward_kinematics)(skel, theta).transforms
    b = jax.vmap(lambda t: jh.forward_kinematics(skel, t).transforms)(theta)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-14)


def _tip_loss(theta, skel, weights):
    return jnp.sum(jh.forward_kinematics(skel, theta).tips * weights)


# one compilation each for both points (and stored by the persistent compilation cache)
_loss = cacheable_jit(_tip_loss)


@cacheable_jit
def _loss_derivatives(theta, skel, weights, v):
    g_theta, g_skel = jax.grad(_tip_loss, argnums=(0, 1))(theta, skel, weights)
    jv = jax.jvp(lambda t: _tip_loss(t, skel, weights), (theta,), (v,))[1]
    return g_theta, g_skel, jv


@pytest.mark.parametrize("at_zero", [True, False])
def test_gradients_match_finite_differences(skel, at_zero):
    """Reverse and forward mode against central differences along random directions (float64),
    at θ = 0 and at a generic posture; the geometry leaves too."""
    rng = np.random.default_rng(3)
    theta0 = jnp.asarray(np.zeros(25) if at_zero else rng.uniform(-0.8, 0.8, 25))
    weights = jnp.asarray(rng.normal(size=(5, 3)))
    eps = 1e-6
    for v in rng.normal(size=(2, 25)):
        v = jnp.asarray(v / np.linalg.norm(v))
        g_rev, g_skel, jv = _loss_derivatives(theta0, skel, weights, v)
        fd = (_loss(theta0 + eps * v, skel, weights) - _loss(theta0 - eps * v, skel, weights)) / (2 * eps)
        assert np.all(np.isfinite(np.asarray(g_rev)))
        np.testing.assert_allclose(float(g_rev @ v), float(fd), atol=1e-8)
        np.testing.assert_allclose(float(jv), float(fd), atol=1e-8)
    # gradients reach the geometry leaves too
    d = np.zeros((20, 3))
    d[7, 1] = eps
    bump = lambda s: eqx.tree_at(lambda k: k.offsets, skel, skel.offsets + s * d)  # noqa: E731
    fd_off = (_loss(theta0, bump(1), weights) - _loss(theta0, bump(-1), weights)) / (2 * eps)
    np.testing.assert_allclose(float(g_skel.offsets[7, 1]), float(fd_off), atol=1e-8)


def test_float32_agrees_with_float64(skel):
    theta = np.random.default_rng(4).uniform(-1, 1, (8, 25))
    skel32 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float32), skel)
    a = jh.forward_kinematics(skel32, jnp.asarray(theta, jnp.float32)).tips
    b = jh.forward_kinematics(skel, jnp.asarray(theta)).tips
    assert a.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-6)


def test_bad_input(skel):
    with pytest.raises(ValueError, match=r"theta: expected shape \(\*batch, 25\), got \(24,\)"):
        jh.forward_kinematics(skel, jnp.zeros(24))
    with pytest.raises(ValueError, match=r"root: expected shape \(\*batch, 4, 4\)"):
        jh.forward_kinematics(skel, jnp.zeros(25), jnp.eye(3))
    with pytest.raises(Exception, match="theta contains NaN or inf"):
        jax.jit(jh.forward_kinematics)(skel, jnp.full(25, jnp.nan))
