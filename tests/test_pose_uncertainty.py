"""The posterior spread a keypoint fit reports (`PoseFit.theta_sd`, `root_rotation_cov`,
`scale_sd`): against the spread of repeated fits under fresh noise, against the errors of fits
to noisy landmarks, and where it is not defined."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import jaxhand as jh
from jaxhand import fitting
from landmark_frames import front_camera, natural_frames

DRAWS = 96
NOISE_M = 0.002


@pytest.fixture(scope="module")
def hand():
    return jh.default_hand()


def _rotation_errors(fitted, true):
    """Rotation vectors (N, 3) [rad] of fitted · trueᵀ, about the world axes."""
    r = np.asarray(fitted)[..., :3, :3] @ np.swapaxes(np.asarray(true)[..., :3, :3], -1, -2)
    return Rotation.from_matrix(r.reshape(-1, 3, 3)).as_rotvec()


@pytest.fixture(scope="module")
def repeated(hand):
    """One posture's 25 keypoints under DRAWS draws of 2 mm noise, fitted without a prior
    (the plain loss, the noise level given, root and size estimated)."""
    lo, hi = np.asarray(hand.limits.lower), np.asarray(hand.limits.upper)
    theta = lo + 0.4 * (hi - lo)  # every angle well inside its limits
    root = np.eye(4)
    root[:3, :3] = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    root[:3, 3] = [0.02, -0.01, 0.4]
    points = np.asarray(hand.kinematics(jnp.asarray(theta), jnp.asarray(root)).keypoints)
    rng = np.random.default_rng(5)
    noisy = points + rng.normal(0.0, NOISE_M, (DRAWS,) + points.shape)
    obs = fitting.Observations(keypoints_3d=fitting.Keypoints3DObs(noisy, noise=NOISE_M))
    fit = fitting.fit_pose(hand, obs, root="estimate", shape="scale", prior=0.0, loss="l2", size_sigma=10.0)
    return theta, root, fit


def test_spread_matches_repeated_fits(hand, repeated):
    """Without a prior the posterior's covariance is the fit's own sampling covariance: the
    predicted standard deviations match the spread of the fits over fresh noise."""
    theta, root, fit = repeated
    assert np.all(np.asarray(fit.converged))
    sd = np.asarray(fit.theta_sd)
    assert sd.shape == (DRAWS, 25) and np.all(np.isfinite(sd)) and np.all(sd > 0)
    fitted = np.asarray(fit.theta)
    lo, hi = np.asarray(hand.limits.lower), np.asarray(hand.limits.upper)
    free = (theta - 3 * sd.mean(0) > lo) & (theta + 3 * sd.mean(0) < hi)  # far from the limits
    assert free.sum() >= 15  # the carpal (X1x) angles are seen only faintly
    ratio = (fitted.std(0) / sd.mean(0))[free]
    # the standard error of a standard deviation from 96 draws is about 7%
    assert 0.85 < np.median(ratio) < 1.15, ratio
    assert np.all((ratio > 0.65) & (ratio < 1.5)), ratio
    # the root rotation: the covariance of the errors against the predicted one
    e = _rotation_errors(fit.root, root)
    cov = np.asarray(fit.root_rotation_cov)
    assert cov.shape == (DRAWS, 3, 3)
    pred = cov.mean(0)
    emp = np.cov(e.T)
    w_pred, w_emp = np.linalg.eigvalsh(pred), np.linalg.eigvalsh(emp)
    np.testing.assert_allclose(np.sqrt(w_emp), np.sqrt(w_pred), rtol=0.3)
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(cov), e)
    assert 0.85 < np.mean(d2 < 7.815) <= 1.0  # the 95% region of chi-square with 3 DOF
    np.testing.assert_allclose(fit.root_rotation_sd_deg, np.degrees(np.sqrt(np.linalg.eigvalsh(cov)[:, -1])))
    # the size factor
    ssd = np.asarray(fit.scale_sd)
    assert ssd.shape == (DRAWS,)
    np.testing.assert_allclose(np.std(np.asarray(fit.scale)), ssd.mean(), rtol=0.3)


def test_noisy_landmarks_fall_within_the_reported_spread(hand):
    """With the prior and the noise level estimated (the defaults), the errors of one-view 2-D
    fits to noisy landmarks are of the size the fit reports."""
    cam = front_camera(hand)
    theta, px = natural_frames(hand, cam, 64, seed=3, noise_px=1.5)
    obs = fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(px[:, None], cam, convention="joints21"))
    fit = fitting.fit_pose(hand, obs, root="estimate", shape="scale")
    sd = np.asarray(fit.theta_sd)
    z = np.abs(np.asarray(fit.theta) - theta) / sd
    assert 0.9 < np.mean(z < 1.96) <= 1.0  # 0.97
    assert 0.3 < np.median(z) < 1.0  # 0.51; 0.67 for a calibrated Gaussian
    e = _rotation_errors(fit.root, np.broadcast_to(np.eye(4), (64, 4, 4)))
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(np.asarray(fit.root_rotation_cov)), e)
    assert np.mean(d2 < 7.815) >= 0.85  # 0.97
    # one view sees a tilt worse than a turn in the image plane: the least determined axis
    # lies across the line of sight, and it is wider than the best by a clear factor
    w, v = np.linalg.eigh(np.asarray(fit.root_rotation_cov))
    assert np.median(np.sqrt(w[:, -1] / w[:, 0])) > 2.0  # 3.5
    sight = np.asarray(cam.world_to_camera)[2, :3]
    assert np.median(np.abs(v[:, :, -1] @ sight)) < 0.3


def test_where_the_spread_is_not_defined(hand):
    """Known angles have none; a known root or size has no covariance (fits with silhouette or
    input stages report None: tests/test_forearm.py, tests/test_pose_fit.py)."""
    cam = front_camera(hand)
    theta, px = natural_frames(hand, cam, 1, seed=4)
    known = np.zeros(25, bool)
    known[jh.dof_index("M2x")] = True
    obs = fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(px[0][None], cam, convention="joints21"),
                               known_mask=known, known_values=theta[0])
    fit = fitting.fit_pose(hand, obs, root="estimate")
    sd = np.asarray(fit.theta_sd)
    assert sd.shape == (25,) and sd[jh.dof_index("M2x")] == 0.0 and np.all(np.delete(sd, jh.dof_index("M2x")) > 0)
    assert fit.scale_sd is None and fit.root_rotation_cov.shape == (3, 3)
    assert fit.theta_sd is fit.theta_sd  # one inverse, kept
    fixed = fitting.fit_pose(hand, fitting.Observations(keypoints_2d=obs.keypoints_2d, root=np.eye(4)), root="known")
    assert fixed.root_rotation_cov is None and fixed.root_rotation_sd_deg is None and fixed.theta_sd is not None


def test_a_detectors_spread_factors_widen_the_report(hand):
    """`KeypointConvention.spread` multiplies the reported standard deviations; it survives
    the JSON round trip; bad factors are refused."""
    cam = front_camera(hand)
    _, px = natural_frames(hand, cam, 1, seed=6, noise_px=1.0)
    shipped = fitting.keypoint_convention("mediapipe21")
    assert shipped.spread is not None and shipped.spread[0] > 1.5  # calibrated on MediaPipe's landmarks
    plain = shipped.replace(spread=None)

    def fit(conv):
        return fitting.fit_pose(hand, fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(px, cam, convention=conv)),
                                root="estimate", shape="scale")

    wide, raw = fit(shipped), fit(plain)
    np.testing.assert_allclose(np.asarray(wide.theta), np.asarray(raw.theta))  # the fit itself is the same
    f_root, f_angles, f_size = shipped.spread
    np.testing.assert_allclose(np.asarray(wide.theta_sd), f_angles * np.asarray(raw.theta_sd))
    np.testing.assert_allclose(np.asarray(wide.root_rotation_cov), f_root**2 * np.asarray(raw.root_rotation_cov))
    np.testing.assert_allclose(np.asarray(wide.scale_sd), f_size * np.asarray(raw.scale_sd))
    back = fitting.KeypointConvention.from_dict("mediapipe21", shipped.to_dict())
    assert back.spread == tuple(round(f, 3) for f in shipped.spread)
    with pytest.raises(ValueError, match="spread"):
        shipped.replace(spread=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="spread"):
        fitting.KeypointConvention.from_dict("x", {**shipped.to_dict(), "spread": {"root": 2.0}})


def test_calibrate_spread_measures_correlated_errors(hand):
    """A detector whose landmarks all lean with a misjudged tilt errs beyond the spread a fit
    reports: `calibrate_spread` widens the root's to cover 95% of such frames. Independent
    noise alone needs no widening."""
    cam = front_camera(hand)
    n = 32
    theta, px = natural_frames(hand, cam, n, seed=8)
    rng = np.random.default_rng(2)
    conv = fitting.keypoint_convention("joints21")
    roots = np.broadcast_to(np.eye(4), (n, 4, 4))
    # each frame's landmarks drawn from the hand turned by a random 6-degree tilt: one error
    # shared by every landmark
    tilted = np.stack([np.eye(4)] * n)
    centre = np.asarray(hand.kinematics(jnp.zeros(25)).keypoints).mean(0)
    for k in range(n):
        r = Rotation.from_rotvec(np.radians(6.0) * rng.normal(size=3) / np.sqrt(3)).as_matrix()
        tilted[k, :3, :3] = r
        tilted[k, :3, 3] = centre - r @ centre
    lean = np.asarray(jh.project(cam, conv.landmarks(hand.kinematics(jnp.asarray(theta), jnp.asarray(tilted)), hand.skeleton))[0])
    noise = rng.normal(0.0, 1.0, px.shape)
    plain = fitting.calibrate_spread(hand, conv, theta, roots, pixels=px + noise, camera=cam)
    leaning = fitting.calibrate_spread(hand, conv, theta, roots, pixels=lean + noise, camera=cam)
    assert plain.n_frames >= 28 and leaning.n_frames >= 28
    assert plain.convention.spread[0] < 1.3 and plain.coverage_before[0] >= 0.85
    assert leaning.convention.spread[0] > 1.5 and leaning.coverage_before[0] < 0.85
    assert np.all(np.asarray(leaning.convention.spread) >= 1.0)
    np.testing.assert_allclose(leaning.covered(leaning.convention.spread)[0], 0.95, atol=1.5 / n)
    with pytest.raises(ValueError, match="coverage"):
        fitting.calibrate_spread(hand, conv, theta, roots, pixels=px, camera=cam, coverage=1.0)
    with pytest.raises(ValueError, match="exactly one"):
        fitting.calibrate_spread(hand, conv, theta, roots)
    with pytest.raises(ValueError, match="camera"):
        fitting.calibrate_spread(hand, conv, theta, roots, pixels=px)
    with pytest.raises(ValueError, match="pixels"):
        fitting.calibrate_spread(hand, conv, theta, roots, pixels=px[:, :20], camera=cam)
    with pytest.raises(ValueError, match="thetas"):
        fitting.calibrate_spread(hand, conv, theta[:5], roots, pixels=px, camera=cam)



def test_a_frame_without_a_usable_matrix_gets_nan():
    """`posterior_spread` on a batch with a non-finite and a singular Gauss-Newton matrix: those
    frames get NaN, the others their inverse."""
    from jaxhand.fitting.keypoint_solver import posterior_spread

    p = 25 + 6 + 1
    good = np.diag(np.arange(1.0, p + 1))
    h = np.stack([good, np.full((p, p), np.nan), np.zeros((p, p))])
    known = np.zeros((3, 25), bool)
    known[0, 3] = True
    sd, cov, log_s = posterior_spread(h, known, root="estimate", shape="scale")
    np.testing.assert_allclose(sd[0], np.where(known[0], 0.0, 1.0 / np.sqrt(np.arange(1.0, 26))))
    np.testing.assert_allclose(cov[0], np.diag(1.0 / np.arange(26.0, 29.0)))
    np.testing.assert_allclose(log_s[0], 1.0 / np.sqrt(p))
    assert np.all(np.isnan(sd[1:])) and np.all(np.isnan(cov[1:])) and np.all(np.isnan(log_s[1:]))
