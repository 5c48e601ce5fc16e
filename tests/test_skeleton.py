import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand as jh
from jaxhand.skeleton import (
    DOF_AXIS,
    DOF_NAMES,
    JOINT_NAMES,
    KEYPOINT_NAMES,
    WEBXR_JOINT_NAMES,
    default_data_path,
    webxr_joint_frames,
)


def test_dof_layout_matches_paper():
    assert len(DOF_NAMES) == 25
    assert DOF_NAMES[:10] == ("T1x", "T1z", "T2x", "T2z", "T3x", "I1x", "I2x", "I2z", "I3x", "I4x")
    two_dof = sorted({n[:2] for n, a in zip(DOF_NAMES, DOF_AXIS) if a == "z"})
    assert two_dof == ["I2", "L2", "M2", "R2", "T1", "T2"]
    assert len(JOINT_NAMES) == 20 and JOINT_NAMES[0] == "W"
    assert len(KEYPOINT_NAMES) == len(WEBXR_JOINT_NAMES) == 25


def test_dof_lookup_by_name_and_by_parts():
    assert jh.dof_index("M2z") == DOF_NAMES.index("M2z")
    assert jh.dof_index("T", 1, "z") == 1
    assert jh.dof_index("L", 4) == 24
    np.testing.assert_array_equal(jh.skeleton.dof_indices(["T1x", "L4x"]), [0, 24])


@pytest.mark.parametrize("bad", ["X9x", "T4x", "I2y", ""])
def test_unknown_dof_name(bad):
    with pytest.raises(ValueError, match="unknown DOF name"):
        jh.dof_index(bad)


def test_default_skeleton_bones_run_along_local_y():
    skel = jh.default_skeleton()
    off = np.asarray(skel.offsets)
    for j, name in enumerate(JOINT_NAMES):
        if name[1:] in ("2", "3", "4"):  # bones between finger joints
            assert off[j, 1] > 0.015 and np.hypot(off[j, 0], off[j, 2]) < 0.35 * off[j, 1], name
    assert np.all(np.asarray(skel.tip_offsets)[:, 1] > 0.01)
    assert 0.16 < float(skel.length()) < 0.20


def test_skeleton_shape_errors():
    skel = jh.default_skeleton()
    with pytest.raises(ValueError, match=r"Skeleton.offsets: expected shape \(20, 3\)"):
        jh.Skeleton(skel.offsets[:5], skel.rest_rotations, skel.tip_offsets)
    with pytest.raises(ValueError, match="Skeleton.side"):
        jh.Skeleton(skel.offsets, skel.rest_rotations, skel.tip_offsets, side="middle")


def test_scaled_to_length():
    skel = jh.default_skeleton()
    big = skel.scaled(length=0.2)
    np.testing.assert_allclose(float(big.length()), 0.2, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(skel.scaled(2.0).tip_offsets), 2 * np.asarray(skel.tip_offsets))
    with pytest.raises(ValueError, match="exactly one of"):
        skel.scaled()
    with pytest.raises(ValueError, match="factor must be positive"):
        skel.scaled(-1.0)


def test_mirrored_hand_is_mirror_image_with_same_angle_meaning(rng=np.random.default_rng(0)):
    right = jh.default_skeleton()
    left = right.mirrored()
    assert left.side == "left" and left.mirrored().side == "right"
    s = np.diag([-1.0, 1.0, 1.0])
    for _ in range(3):
        theta = jnp.asarray(rng.uniform(-0.6, 0.6, 25))
        fr, fl = jh.forward_kinematics(right, theta), jh.forward_kinematics(left, theta)
        np.testing.assert_allclose(np.asarray(fl.keypoints), np.asarray(fr.keypoints) @ s, atol=1e-12)
        # frames stay proper rotations
        np.testing.assert_allclose(np.linalg.det(np.asarray(fl.transforms)[:, :3, :3]), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(left.mirrored().offsets), np.asarray(right.offsets), atol=1e-15)


def test_left_glb_is_close_to_mirrored_right():
    from jaxhand.hand import load_gltf_hand

    left_file = load_gltf_hand(default_data_path("left.glb"), side="left").skeleton  # tips on its own skin
    mirrored = jh.default_skeleton().mirrored()
    zero = jnp.zeros(25)
    a = np.asarray(jh.forward_kinematics(left_file, zero).keypoints)
    b = np.asarray(jh.forward_kinematics(mirrored, zero).keypoints)
    assert np.abs(a - b).max() < 0.01  # the two files are near-mirror images (within a cm)


def test_gltf_without_joints(tmp_path):
    import pygltflib

    path = tmp_path / "empty.glb"
    g = pygltflib.GLTF2(nodes=[pygltflib.Node(name="wrist")], scenes=[pygltflib.Scene(nodes=[0])], scene=0)
    g.save(str(path))
    with pytest.raises(ValueError, match="missing WebXR hand joints"):
        webxr_joint_frames(path)


def test_with_bone_scales_takes_a_batch_as_vmap_would_and_checks_it():
    """(*batch, 24) factors give the skeleton `jax.vmap` over them gives (every leaf batched),
    on the host for concrete factors; bad factors raise, batched or not."""
    import jax

    from jaxhand.skeleton import N_BONES

    skel = jh.default_hand().skeleton
    factors = np.random.default_rng(0).uniform(0.85, 1.15, (2, 3, N_BONES))
    got = skel.with_bone_scales(factors)
    want = jax.vmap(jax.vmap(skel.with_bone_scales))(jnp.asarray(factors))
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)
    one = skel.with_bone_scales(factors[0, 0])
    np.testing.assert_allclose(np.asarray(one.offsets), np.asarray(got.offsets[0, 0]), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(one.rest_rotations), np.asarray(skel.rest_rotations))
    with pytest.raises(ValueError, match="scales must be positive and finite"):
        skel.with_bone_scales(np.where(np.arange(N_BONES) == 3, -1.0, factors))
    with pytest.raises(ValueError, match=r"scales must have shape \(\*batch, 24\)"):
        skel.with_bone_scales(np.ones((2, 23)))


def test_a_batch_of_skeletons_has_lengths_mirror_images_and_scales_hand_by_hand():
    """`length`, `mirrored` and `scaled` of a batch of skeletons (`with_bone_scales` of (2, 3, 24)
    factors, like a batched fit's `PoseFit.skeleton`) against one hand at a time (all three
    raised JAX's or NumPy's shape errors before)."""
    from jaxhand.skeleton import N_BONES

    skel = jh.default_skeleton()
    factors = np.random.default_rng(1).uniform(0.85, 1.15, (2, 3, N_BONES))
    batch = skel.with_bone_scales(factors)
    lengths = batch.length()
    assert lengths.shape == (2, 3)
    mirrored, bigger, to_length = batch.mirrored(), batch.scaled(1.1), batch.scaled(length=0.2)
    assert mirrored.side == "left" and mirrored.offsets.shape == (2, 3, 20, 3)
    np.testing.assert_allclose(np.asarray(to_length.length()), 0.2, rtol=1e-12)
    for i, j in np.ndindex(2, 3):
        one = skel.with_bone_scales(factors[i, j])
        np.testing.assert_allclose(float(lengths[i, j]), float(one.length()), rtol=1e-14)
        for got, want in ((mirrored, one.mirrored()), (bigger, one.scaled(1.1)), (to_length, one.scaled(length=0.2))):
            for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
                np.testing.assert_allclose(np.asarray(a[i, j]), np.asarray(b), rtol=1e-13, atol=1e-16)
    # bone scales of a batch: one factor per bone and hand (the batch was taken twice, (2, 3, 2, 3))
    again = batch.with_bone_scales(factors[::-1])
    for a, b in zip(jax.tree_util.tree_leaves(again), jax.tree_util.tree_leaves(skel.with_bone_scales(factors * factors[::-1]))):
        assert a.shape == b.shape
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-13, atol=1e-16)
    with pytest.raises(ValueError, match=r"scales of batch shape \(4,\) for a batch of \(2, 3\) skeletons"):
        batch.with_bone_scales(np.ones((4, N_BONES)))


def test_scaled_is_differentiable_in_its_factor():
    """`Skeleton.scaled` and `Hand.scaled` of a traced factor (a TracerArrayConversionError
    before): the length's derivative is the rest length, a hand's vertices' against central
    differences; a factor that is not positive raises under jit too."""
    from jaxhand.hand import load_gltf_hand

    skel = jh.default_skeleton()
    np.testing.assert_allclose(float(jax.grad(lambda s: skel.scaled(s).length())(1.1)), float(skel.length()), rtol=1e-12)
    hand = load_gltf_hand(default_data_path("right.glb"))
    w = jnp.asarray(np.random.default_rng(2).normal(size=hand.surface.vertices.shape))
    f = lambda s: jnp.sum(w * hand.scaled(s).surface.vertices)
    fd = (f(1.1 + 1e-6) - f(1.1 - 1e-6)) / 2e-6
    np.testing.assert_allclose(float(jax.jit(jax.grad(f))(1.1)), float(fd), rtol=1e-7)
    with pytest.raises(Exception, match="scaled: factor must be positive"):
        jax.jit(lambda s: skel.scaled(s).offsets)(-1.0)
