"""The array annotations of the public API are true: jaxtyping's runtime checks (with beartype)
switched on for the whole `jaxhand` package by its import hook, in a fresh process (the hook
must be installed before the package is imported), over the main entry points called as users
call them, with NumPy and JAX arrays, single and batched; and a wrong shape is caught by the
annotation itself."""

import subprocess
import sys
import textwrap

import pytest

pytest.importorskip("beartype")

_SCRIPT = textwrap.dedent(
    """
    import jaxtyping
    jaxtyping.install_import_hook(["jaxhand"], "beartype.beartype")

    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    import jaxhand as jh
    from jaxhand import fitting

    rng = np.random.default_rng(0)
    skel, dyn, limits = jh.default_skeleton(), jh.default_dynamics(), jh.default_limits()
    theta_np = rng.uniform(0.0, 0.5, 25)
    batch_np = rng.uniform(0.0, 0.5, (3, 25))
    root = np.eye(4)
    mask = np.zeros(25, bool)
    mask[[0, 10, 11, 12, 13, 14]] = True

    checked = 0
    for theta in (theta_np, jnp.asarray(theta_np), batch_np):
        r = root if theta.ndim == 1 else np.broadcast_to(root, (3, 4, 4))
        kin = jh.forward_kinematics(skel, theta, r)
        jh.natural_posture(dyn, theta * 0.1)
        jh.natural_posture(dyn, theta * 0.1, limits=limits)
        jh.complete_posture(dyn, np.broadcast_to(mask, theta.shape), theta)
        jh.conditional_posture(dyn, np.broadcast_to(mask, theta.shape), theta)
        jh.log_prior(dyn, theta)
        jh.to_webxr_joints(skel, theta, r)
        checked += 1
    jh.sample_prior(jax.random.key(0), dyn, 4)
    jh.posture_covariance(dyn)

    hand = jh.default_hand()
    verts, normals = hand.pose(jnp.asarray(theta_np))
    jh.skin(hand.surface, jh.kinematics.skinning_transforms(skel, theta_np))
    cam = jh.camera.look_at(np.array([0.0, -0.1, 0.5]), np.array([0.0, 0.0, 0.08]), width=32, height=32)
    jh.project(cam, np.asarray(kin.keypoints))
    jh.soft_silhouette(verts, hand.faces, cam)

    matrices = jh.to_webxr_joints(skel, theta_np, root)
    jh.from_webxr_joints(matrices, refine=False)  # the public annotations; the refinement is optimistix's
    keypoints = np.asarray(jh.forward_kinematics(skel, theta_np).keypoints)
    fit = fitting.fit_pose(hand, fitting.Observations(keypoints_3d=fitting.Keypoints3DObs(keypoints)))
    assert fit.theta.shape == (25,)

    # A wrong shape: the annotation's own check, before the function body.
    try:
        jh.natural_posture(dyn, np.zeros(24))
    except (jaxtyping.TypeCheckError, ValueError) as e:
        assert "25" in str(e), e
    else:
        raise AssertionError("a (24,) tau_hat was accepted")
    # checked while tracing, so never loaded from jaxhand.program_store untraced
    from jaxhand import program_store
    assert not program_store._storable_function(jh.kinematics._forward_kinematics.__wrapped__)
    print("annotations hold", checked)
    """
)


def test_public_api_under_jaxtyping_runtime_checks():
    out = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-6000:]
    assert "annotations hold 3" in out.stdout
