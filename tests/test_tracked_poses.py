"""Real tracked hand poses (tests/data/handy_poses.json, 110 Quest-tracked poses of one person)
through the model: the file, the fit of our angles to them, and fit_prior on the result."""

import json
from pathlib import Path

import numpy as np
import pytest

import jaxhand as jh
from jaxhand.skeleton import N_DOF, WEBXR_JOINT_NAMES

DATA = Path(__file__).parent / "data" / "handy_poses.json"
PARENT = [0, 0, 1, 2, 3] + [j for f in range(4) for j in (0, 5 + 5 * f, 6 + 5 * f, 7 + 5 * f, 8 + 5 * f)]


def _joints():
    poses = json.loads(DATA.read_text(encoding="utf-8"))["poses"]
    x = np.stack([np.asarray(p["joints_mm"], float) / 1000.0 for p in poses])
    left = np.array([p["hand"] == "left" for p in poses])
    x[left, :, 0] *= -1.0  # the left hand's wrist space mirrors the right's
    return x, left


def test_the_file_is_both_hands_in_the_wrist_frame():
    x, left = _joints()
    assert x.shape == (110, len(WEBXR_JOINT_NAMES), 3) and left.sum() == 55
    np.testing.assert_array_equal(x[:, 0], 0.0)  # the wrist is the origin
    bones = np.linalg.norm(x[:, 1:] - x[:, PARENT[1:]], axis=-1)
    # one person's two hands: the same bones within the source's 1 mm rounding (a wrong mirror
    # or joint order would not change lengths, so check the thumb is on the same side too)
    np.testing.assert_allclose(np.median(bones[left], 0), np.median(bones[~left], 0), atol=2.5e-3)
    assert np.all(x[:, 1, 0] < 0) and np.all(x[:, 20, 0] > 0)  # thumb CMC at -x, little MCP at +x


@pytest.mark.slow
def test_fit_and_prior_on_the_tracked_poses():
    """The reading of benchmarks/tracked_poses.py: the person's skeleton measured from the
    positions, then the angles by least squares; fit_prior on the angles."""
    import equinox as eqx
    import jax

    from jaxhand import fitting

    x, left = _joints()
    hand = jh.default_hand()
    subject = eqx.tree_at(lambda h: h.skeleton, hand, jh.webxr.measured_skeleton(x))
    obs = fitting.Observations(keypoints_3d=fitting.Keypoints3DObs(x, noise=0.001))
    fit = fitting.fit_pose(subject, obs, root="estimate", shape="known", prior=0.0, loss="l2")  # no energy prior
    kp = np.asarray(jax.vmap(lambda t, r: jh.forward_kinematics(subject.skeleton, t, r).keypoints)(fit.theta, fit.root))
    err = np.linalg.norm(kp - x, axis=-1)
    assert np.all(np.asarray(fit.converged))
    assert err.mean() < 2.5e-3 and abs(err[left].mean() - err[~left].mean()) < 0.5e-3, (err.mean(), err[left].mean())
    assert np.sum(err.max(axis=1) > 10e-3) <= 6  # a few poses our joints cannot make (4 of 110)
    theta = np.asarray(fit.theta)
    # maximum likelihood on real postures runs some springs to 0 (regression: exactly 0, which
    # the Dynamics check rejected); they are held at the floor and the energy is usable
    prior = fitting.fit_prior(theta, jh.default_dynamics())
    assert prior.converged and prior.floored
    prior.dynamics.checked()
    mask = np.broadcast_to(np.array([n[0] in "TM" for n in jh.DOF_NAMES]), theta.shape)
    out = np.asarray(jh.complete_posture(prior.dynamics, mask, theta))
    assert out.shape == (110, N_DOF) and np.all(np.isfinite(out))
