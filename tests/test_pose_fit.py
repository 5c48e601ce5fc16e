"""fit_pose (inverse pose estimation) and fit_dynamics_silhouettes: small synthetic problems.

Targets come from the moderngl rasterizer (not from soft_silhouette), so the fits are not
circular. Images are small (48 to 64 px) and few DOF are free, to keep the file lean.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from jaxhand.camera import default_views, look_at, project
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.dynamics import total_energy
from jaxhand.equilibrium import direct_inputs
from jaxhand.fitting.bounded_angles import bounded_angles, unbounded_angles
from jaxhand.fitting.observations import Keypoints2DObs, Keypoints3DObs, Observations, SilhouetteObs
from jaxhand.fitting.pose_fit import fit_pose
from jaxhand.fitting.pose_residuals import SILHOUETTE_NOISE, PoseSetup, pose_loss, prior_temperature, residual_terms, theta_from_free
from jaxhand.fitting.silhouette_dynamics import SilhouetteMotions, fit_dynamics_silhouettes
from jaxhand.fitting.silhouette_solver import StageLevenbergMarquardt
from jaxhand.hand import default_hand
from jaxhand.skeleton import DOF_NAMES

S = 64


@pytest.fixture(scope="module")
def hand():
    return default_hand()


@pytest.fixture(scope="module")
def truth(hand):
    tau = direct_inputs({"I2x": 0.8, "I3x": 0.6, "M2x": 0.5, "T2x": 0.5, "L2x": 0.6, "R3x": 0.5})
    return hand.natural(tau)


@pytest.fixture(scope="module")
def cams(hand):
    return default_views(hand.posed_vertices(jnp.zeros(25)), n=3, width=S, height=S)


@pytest.fixture(scope="module")
def renderer():
    render = pytest.importorskip("jaxhand.render.rasterizer")
    r = render.Renderer(S, S)
    yield r
    r.close()


def _masks(renderer, hand, theta, cams):
    return renderer.silhouette(np.asarray(hand.posed_vertices(theta)), np.asarray(hand.faces), cams)


def _known_except(names):
    mask = np.ones(25, bool)
    for n in names:
        mask[DOF_NAMES.index(n)] = False
    return jnp.asarray(mask)


def test_bounded_angles_roundtrip_and_limits(hand):
    lo, hi = hand.limits.lower, hand.limits.upper
    theta = 0.5 * (lo + hi) + 0.3 * (hi - lo) * jnp.sin(jnp.arange(25.0))
    np.testing.assert_allclose(bounded_angles(unbounded_angles(theta, lo, hi), lo, hi), theta, atol=1e-10)
    big = bounded_angles(jnp.full(25, 50.0), lo, hi)
    assert bool(jnp.all(big <= hi)) and bool(jnp.all(bounded_angles(-jnp.full(25, 50.0), lo, hi) >= lo))
    inf = jnp.full(25, jnp.inf)
    np.testing.assert_allclose(bounded_angles(theta, -inf, inf), theta)  # unbounded: identity
    one_sided = bounded_angles(unbounded_angles(theta, lo - 1.0, inf), lo - 1.0, inf)
    np.testing.assert_allclose(one_sided, theta, atol=1e-9)
    # a margin of NaN gave NaN, of 0.5 or more one value for every angle, silently
    for margin in (float("nan"), 0.0, 0.5, 0.7, -0.1):
        with pytest.raises(ValueError, match=r"^margin: expected a fraction in \(0, 0.5\)"):
            unbounded_angles(theta, lo, hi, margin=margin)


def test_silhouettes_perturbed_start_converges(hand, truth, cams, renderer):
    free = ["I2x", "M2x"]
    known = _known_except(free)
    obs = Observations(known_mask=known, known_values=truth, silhouettes=SilhouetteObs(_masks(renderer, hand, truth, cams), cams))
    init = truth + jnp.where(known, 0.0, 0.15)
    # two stages of one shape (one compilation): the soft targets are re-calibrated in between
    fit = fit_pose(hand, obs, init=init, schedule=[(S, 0.5), (S, 0.5)], max_steps=6)
    err = np.rad2deg(np.abs(np.asarray(fit.theta - truth)))
    assert err.max() < 2.5, err  # started 8.6 deg off on two DOF (a 64 px pixel is ~4.5 mm here)
    np.testing.assert_array_equal(np.asarray(fit.theta)[np.asarray(known)], np.asarray(truth)[np.asarray(known)])
    assert fit.consistent, fit.issues
    assert np.all(np.asarray(fit.iou) > 0.95)
    assert set(fit.losses) == {"silhouette", "prior"}
    # silhouette-only: the default prior weight is the posterior's, SILHOUETTE_NOISE² / T
    weight = SILHOUETTE_NOISE**2 / prior_temperature()
    np.testing.assert_allclose(fit.losses["prior"], weight * total_energy(hand.dynamics, fit.theta), rtol=1e-8)


def test_masks_that_cannot_support_a_fit_are_never_converged(hand, truth, cams, renderer):
    """Empty masks in every view leave nothing but the prior to fit: such a fit was reported
    converged when its solver stopped. The fit above (its compiled program), its stages ending at
    their first accepted step (ftol 1), so that the solver itself reports success."""
    known = _known_except(["I2x", "M2x"])
    init = truth + jnp.where(known, 0.0, 0.15)
    solver = StageLevenbergMarquardt(1e-5, 1e-5, ftol=1.0, final_ftol=1.0)
    masks = _masks(renderer, hand, truth, cams)
    for seen in (0, 1):  # no view with a mask; one
        target = np.concatenate([np.zeros_like(masks[:2]), masks[2:] * seen])
        obs = Observations(known_mask=known, known_values=truth, silhouettes=SilhouetteObs(target, cams))
        fit = fit_pose(hand, obs, init=init, schedule=[(S, 0.5), (S, 0.5)], max_steps=6, solver=solver)
        assert bool(fit.converged) == bool(seen) and fit.stage_steps[-1] < 6, (fit.converged, fit.issues)
        assert not fit.consistent and any("view 0: the target mask is empty" in m for m in fit.issues), fit.issues


def test_masks_of_weight_0_do_not_support_a_fit(hand, truth, cams, renderer):
    """`SilhouetteObs(weight=0)` as the only observation leaves the free angles to the prior:
    such a fit was reported converged (and consistent). The compiled program of the test above."""
    known = _known_except(["I2x", "M2x"])
    init = truth + jnp.where(known, 0.0, 0.15)
    solver = StageLevenbergMarquardt(1e-5, 1e-5, ftol=1.0, final_ftol=1.0)
    masks = _masks(renderer, hand, truth, cams)
    obs = Observations(known_mask=known, known_values=truth, silhouettes=SilhouetteObs(masks, cams, weight=0.0))
    fit = fit_pose(hand, obs, init=init, schedule=[(S, 0.5), (S, 0.5)], max_steps=6, solver=solver)
    assert not bool(fit.converged) and not fit.consistent, (fit.converged, fit.issues)
    assert "silhouettes: weight 0; the masks do not enter the fit, whose answer is the prior's" in fit.issues, fit.issues


def test_keypoints_3d_and_2d(hand, truth, cams):
    """Also the regression test of the solver path: Levenberg-Marquardt with the default
    forward-mode Jacobian, through the bounded angles ("angles") and through complete_posture
    with limits (active set + Cholesky, "inputs"); no lineax.linear_solve in the residual."""
    kp = hand.kinematics(truth).keypoints
    # 3-D keypoints: all 25 angles from the rest posture
    fit3 = fit_pose(hand, Observations(keypoints_3d=Keypoints3DObs(kp)), prior=1e-8, max_steps=30)
    assert float(fit3.keypoint_rms_mm) < 0.05
    assert np.rad2deg(np.abs(np.asarray(fit3.theta - truth))).max() < 0.5
    assert fit3.consistent and bool(fit3.converged)
    # 2-D keypoints in two views, some hidden; "inputs" parametrisation with the energy prior.
    uv = jnp.stack([project(c, kp)[0] for c in cams[:2]])
    visible = np.ones((2, 25), bool)
    visible[0, 5:10] = False
    obs2 = Observations(keypoints_2d=Keypoints2DObs(uv, cams[:2], visible=jnp.asarray(visible)))
    fit2 = fit_pose(hand, obs2, parametrisation="inputs", prior=1e-8, max_steps=30)
    assert float(fit2.keypoint_rms_px) < 0.05
    assert np.rad2deg(np.abs(np.asarray(fit2.theta - truth))).mean() < 1.0
    assert fit2.tau_hat is not None and fit2.tau_hat.shape == (25,)
    assert fit2.theta_sd is None and fit3.theta_sd is not None  # the stages' answer has no keypoint spread


def test_known_angles_are_held(hand, truth):
    known = np.zeros(25, bool)
    known[[0, 2, 4, 11, 13]] = True
    kp = hand.kinematics(truth).keypoints
    # ("angles" holds them in test_silhouettes_perturbed_start_converges)
    obs = Observations(known_mask=jnp.asarray(known), known_values=truth, keypoints_3d=Keypoints3DObs(kp))
    fit = fit_pose(hand, obs, parametrisation="inputs", max_steps=5)
    np.testing.assert_array_equal(np.asarray(fit.theta)[known], np.asarray(truth)[known])
    # nothing but known angles, "inputs": the paper's completion (τ̂ = 0 on the others)
    obs = Observations(known_mask=jnp.asarray(known), known_values=truth)
    fit = fit_pose(hand, obs, parametrisation="inputs", max_steps=5)
    expect = hand.complete(jnp.asarray(known), truth)
    np.testing.assert_allclose(fit.theta, expect, atol=1e-6)


_MOVED_ROOT = np.array([0.02, -0.01, 0.03, 0.001, -0.002, 0.0005])


@pytest.mark.parametrize(
    "mode, free_root, y",
    [
        ("angles", False, np.array([0.3, -0.2, 0.1])),
        # the root's six variables away from a rotation of 0 (where the stages start)
        ("inputs", True, np.concatenate([[0.4, 0.3, 0.2], _MOVED_ROOT])),
        # at a rotation of 0; and inputs without the root (each case compiles its own program)
        pytest.param("angles", True, np.array([0.3, -0.2, 0.1, 0, 0, 0, 0, 0, 0]), marks=pytest.mark.slow),
        pytest.param("inputs", False, np.array([0.4, 0.3, 0.2]), marks=pytest.mark.slow),
    ],
)
def test_loss_gradient_matches_finite_differences(hand, truth, mode, free_root, y):
    small = default_views(hand.posed_vertices(jnp.zeros(25)), n=1, width=32, height=32)
    import jaxhand.render.rasterizer as rr

    with rr.Renderer(32, 32) as r:
        masks = r.silhouette(np.asarray(hand.posed_vertices(truth)), np.asarray(hand.faces), small)
    kp = hand.kinematics(truth).keypoints
    known = _known_except(["I2x", "M3x", "T2x"])
    obs = Observations(
        known_mask=known,
        known_values=jnp.zeros(25),
        silhouettes=SilhouetteObs(masks, small),
        keypoints_3d=Keypoints3DObs(kp),
        keypoints_2d=Keypoints2DObs(project(small[0], kp)[0][None], small),
    )
    free = tuple(int(i) for i in np.flatnonzero(~np.asarray(known)))
    y = jnp.asarray(y, jnp.float64)
    setup = PoseSetup(mode, free, (32, 32), 2.0, None, free_root=free_root)
    args = (hand, obs, setup, jnp.asarray(1e-2), None)
    # one compiled program gives the gradient and the finite differences' losses (eager grad
    # would dispatch op by op; a second program for the loss alone would double the compile)
    value_and_grad = cacheable_jit(jax.value_and_grad(lambda y: pose_loss(y, args)))
    g = value_and_grad(y)[1]
    f = lambda y: value_and_grad(y)[0]
    eps = 1e-6
    fd = np.array([(f(y.at[i].add(eps)) - f(y.at[i].add(-eps))) / (2 * eps) for i in range(y.size)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6, err_msg=f"{mode}, free_root={free_root}")


def test_inputs_prior_is_the_posture_energy(hand, truth):
    """"inputs": the prior term is E(θ(τ̂)) (the posture prior's law of τ̂), not |τ̂|², whose
    scale the calibrated springs (a hundred times apart) make meaningless."""
    known = _known_except(["I2x", "M2x"])
    obs = Observations(known_mask=known, known_values=truth)
    setup = PoseSetup("inputs", tuple(int(i) for i in np.flatnonzero(~np.asarray(known))), None, 1.0, None)
    tau = jnp.array([0.3, -0.2])
    terms = residual_terms(tau, hand, obs, setup, jnp.asarray(0.7))
    theta = theta_from_free(tau, hand, obs, setup)
    np.testing.assert_allclose(0.5 * jnp.sum(terms["prior"] ** 2), 0.7 * total_energy(hand.dynamics, theta), rtol=1e-10)


def test_bad_input(hand, truth, cams, renderer):
    masks = _masks(renderer, hand, truth, cams)
    with pytest.raises(ValueError, match="wrong size"):
        SilhouetteObs(masks[:, :32, :32], cams)
    with pytest.raises(ValueError, match="one mask per camera"):
        SilhouetteObs(masks[:2], cams)
    with pytest.raises(ValueError, match="1 to 4 views"):
        SilhouetteObs(np.concatenate([masks, masks]), cams + cams)
    with pytest.raises(ValueError, match="given together"):
        Observations(known_mask=jnp.zeros(25, bool))
    with pytest.raises(ValueError, match="Keypoints3DObs.points"):
        Keypoints3DObs(jnp.zeros((21, 3)))
    obs = Observations(silhouettes=SilhouetteObs(masks, cams))
    with pytest.raises(ValueError, match="parametrisation"):
        fit_pose(hand, obs, parametrisation="euler")
    with pytest.raises(ValueError, match="init: expected shape"):
        fit_pose(hand, obs, init=jnp.zeros(24))
    with pytest.raises(ValueError, match="unknown DOF names"):
        fit_pose(hand, obs, parametrisation="inputs", input_dofs=["X9x"])
    with pytest.raises(ValueError, match="schedule"):
        fit_pose(hand, obs, schedule=[(50, 1.0)])
    # the stages' tolerances went to optimistix unchecked (a NaN is never met; a string failed in its
    # solver: "RuntimeError: Type of `other` not understood")
    for name, bad in (("rtol", "1e-5"), ("rtol", np.nan), ("atol", -1e-5), ("atol", np.inf)):
        with pytest.raises(ValueError, match=rf"^{name}: expected a finite number >= 0"):
            fit_pose(hand, obs, **{name: bad})


def test_reported_not_raised(hand, truth, cams, renderer):
    """Empty masks, a camera that does not see the hand, and silhouettes that contradict the
    known angles are reported in the result (all angles known: no solve needed)."""
    all_known = jnp.ones(25, bool)
    masks = _masks(renderer, hand, truth, cams)
    # silhouettes of `truth` against known angles of the rest posture: a contradiction
    fit = fit_pose(hand, Observations(known_mask=all_known, known_values=jnp.zeros(25), silhouettes=SilhouetteObs(masks, cams)))
    assert not fit.consistent and any("contradict" in m for m in fit.issues), fit.issues
    # consistent known angles
    fit = fit_pose(hand, Observations(known_mask=all_known, known_values=truth, silhouettes=SilhouetteObs(masks, cams)))
    assert fit.consistent, fit.issues
    # an empty mask
    empty = masks.copy()
    empty[1] = False
    fit = fit_pose(hand, Observations(known_mask=all_known, known_values=truth, silhouettes=SilhouetteObs(empty, cams)))
    assert any("view 1: the target mask is empty" in m for m in fit.issues), fit.issues
    # a camera looking away from the hand
    away = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 2.0), (0.0, 1.0, 0.0), width=S, height=S)
    obs = Observations(known_mask=all_known, known_values=truth, silhouettes=SilhouetteObs(np.zeros((1, S, S), bool), [away]))
    fit = fit_pose(hand, obs)
    assert any("does not see the hand" in m for m in fit.issues), fit.issues
    # 3-D keypoints that contradict the known angles
    kp = hand.kinematics(truth).keypoints
    fit = fit_pose(hand, Observations(known_mask=all_known, known_values=jnp.zeros(25), keypoints_3d=Keypoints3DObs(kp)))
    assert any("keypoints_3d" in m for m in fit.issues)


def test_silhouette_motions_bad_input(hand):
    size = 32
    cams = default_views(hand.posed_vertices(jnp.zeros(25)), n=2, width=size, height=size)
    tau = jnp.stack([direct_inputs({"I2x": 1.0}), direct_inputs({"I2x": 0.5})])
    masks = np.zeros((2, 2, size, size), bool)
    data = SilhouetteMotions(masks, cams, tau_hat=tau)
    with pytest.raises(ValueError, match="unknown couplings"):
        fit_dynamics_silhouettes(hand.dynamics, hand, data, gains=["I2x-T1x"])
    with pytest.raises(ValueError, match="unknown DOF names"):
        fit_dynamics_silhouettes(hand.dynamics, hand, data, stiffness=["Q1x"])
    with pytest.raises(ValueError, match="at least one"):
        fit_dynamics_silhouettes(hand.dynamics, hand, data)
    # fit_dynamics fits angles only (one function, one return type) and points to this entry
    from jaxhand.fitting import fit_dynamics

    with pytest.raises(ValueError, match="got SilhouetteMotions .*use jaxhand.fitting.fit_dynamics_silhouettes"):
        fit_dynamics(hand.dynamics, data)
    with pytest.raises(ValueError, match="size: must divide"):
        fit_dynamics_silhouettes(hand.dynamics, hand, data, stiffness=["I2x"], size=(20, 20))
    # 0 raised a ZeroDivisionError, 16.5 was read as 16, True as 1, "16" as (1, 6)
    for bad in (0, (0, 32), (-16, -16), "16", (16.5, 16), True):
        with pytest.raises(ValueError, match=r"^size: expected None, an int or \(height, width\) positive integers"):
            fit_dynamics_silhouettes(hand.dynamics, hand, data, stiffness=["I2x"], size=bad)
    # options that cannot mean anything (2.5 steps ran 2, NaN and negative tolerances were taken)
    for kw, match in (({"max_steps": 0}, "max_steps: expected a positive integer"), ({"max_steps": 2.5}, "max_steps"),
                      ({"rtol": np.nan}, "rtol: expected a finite number >= 0"), ({"atol": -1e-5}, "atol")):
        with pytest.raises(ValueError, match=rf"^{match}"):
            fit_dynamics_silhouettes(hand.dynamics, hand, data, stiffness=["I2x"], **kw)
    # nothing to fit: K[I2x] ran off to 2e-9 N·m/rad, reported identifiable
    with pytest.raises(ValueError, match=r"^data.masks: every mask is empty"):
        fit_dynamics_silhouettes(hand.dynamics, hand, data, stiffness=["I2x"])
    with pytest.raises(ValueError, match="wrong size"):
        SilhouetteMotions(masks[..., :20], cams, tau_hat=tau)
    with pytest.raises(ValueError, match="needs tau_hat"):
        SilhouetteMotions(masks, cams)
    with pytest.raises(ValueError, match=r"expected shape \(n, C=2"):
        SilhouetteMotions(masks[:, :1], cams, tau_hat=tau)
    # refused as SilhouetteObs refuses them: a NaN pixel was read as empty (NaN >= 0.5 is False),
    # a mask of 2.0 as a silhouette, a complex one lost its imaginary part, strings failed in JAX
    for value, match in ((np.nan, r"got min 0, max 0 and NaN$"), (2.0, r"got min 0, max 2$")):
        bad = np.zeros(masks.shape)
        bad[0, 1, 4, 4] = value
        with pytest.raises(ValueError, match=r"^SilhouetteMotions.masks: expected values in \[0, 1\] \(or bool\), " + match):
            SilhouetteMotions(bad, cams, tau_hat=tau)
    for bad in (masks.astype(complex), np.full(masks.shape, "1")):
        with pytest.raises(ValueError, match=r"^SilhouetteMotions.masks: expected real numbers"):
            SilhouetteMotions(bad, cams, tau_hat=tau)
    # inputs that are not real numbers: a complex tau_hat lost its imaginary part (a warning), a
    # string one failed unnamed inside JAX
    for kw, name in ((dict(tau_hat=np.asarray(tau).astype(complex)), "tau_hat"), (dict(tau_hat=np.full(np.shape(tau), "1")), "tau_hat"),
                     (dict(known_mask=np.ones(np.shape(tau), bool), known_values=np.full(np.shape(tau), "1")), "known_values")):
        with pytest.raises(ValueError, match=rf"^SilhouetteMotions.{name}: expected real numbers"):
            SilhouetteMotions(masks, cams, **kw)
    assert float(SilhouetteMotions(np.full(masks.shape, 1.0 + 1e-12), cams, tau_hat=tau).masks.max()) == 1.0


@pytest.mark.slow
def test_stiffness_from_silhouettes(hand):
    """(slow: ~35 s) K of the index MCP from two views of two driven motions."""
    size = 48
    cams = default_views(hand.posed_vertices(jnp.zeros(25)), n=2, width=size, height=size)
    truth = hand.dynamics
    i = DOF_NAMES.index("I2x")
    # only K of I2x differs (every other leaf, the springs' rest posture included, as the model's)
    truth = eqx.tree_at(lambda d: d.stiffness, truth, truth.stiffness.at[i].multiply(1.3))
    tau = jnp.stack([direct_inputs({"I2x": 1.0}), direct_inputs({"I2x": 0.5})])
    import jaxhand.render.rasterizer as rr
    from jaxhand.equilibrium import natural_posture

    with rr.Renderer(size, size) as r:
        masks = r.silhouette(np.asarray(hand.posed_vertices(natural_posture(truth, tau))), np.asarray(hand.faces), cams)
    data = SilhouetteMotions(masks, cams, tau_hat=tau)
    fit = fit_dynamics_silhouettes(hand.dynamics, hand, data, stiffness=["I2x"], max_steps=8)
    # started 23% off; 48 px and two views are coarse (the benchmark does 64 px, three views)
    assert abs(float(fit.stiffness[0]) / float(truth.stiffness[i]) - 1) < 0.15, fit.stiffness
    assert fit.iou.shape == (2, 2) and float(fit.iou.min()) > 0.85 and bool(fit.consistent), fit.iou
    # masks of another motion (the same ones mirrored left to right): whatever K the solver
    # lands on explains none of them, and the fit says so (converged=True before)
    other = fit_dynamics_silhouettes(hand.dynamics, hand, SilhouetteMotions(masks[..., ::-1], cams, tau_hat=tau),
                                     stiffness=["I2x"], max_steps=64)
    assert bool(other.result == optx.RESULTS.successful) and bool(other.report.identifiable)
    assert not bool(other.consistent) and not bool(other.converged), other.iou
    assert other.status == "inconsistent with the masks" and float(other.iou.max()) < 0.6, other.iou


def test_keypoints_that_cannot_support_a_fit_are_never_consistent(hand, truth, cams):
    """Issue 13, item 17: all-NaN 3-D or 2-D keypoints (a frame of a batch, the estimated root
    too) and 2-D keypoints seen by a camera that faces away from the hand are flagged, never
    ``converged=True, consistent=True`` at the rest posture."""
    kp = np.asarray(hand.kinematics(truth).keypoints)
    away = look_at((0.0, 0.0, 1.0), (0.0, 0.0, 2.0), (0.0, 1.0, 0.0), width=S, height=S)
    uv = np.asarray(project(cams[0], jnp.asarray(kp))[0])
    # one compiled fit: frame 0 has both kinds, frame 1 nothing but NaN
    obs = Observations(keypoints_3d=Keypoints3DObs(np.stack([kp, np.full_like(kp, np.nan)])),
                       keypoints_2d=Keypoints2DObs(np.stack([uv, np.full_like(uv, np.nan)]), [away]))
    fit = fit_pose(hand, obs, root="estimate", max_steps=10, noise_rounds=1)
    assert not fit.consistent and not np.asarray(fit.converged)[1], (fit.converged, fit.issues)
    assert any(m.startswith("keypoints_3d: no visible keypoint (frame 1") for m in fit.issues), fit.issues
    assert any("view 0: the fitted hand lies behind the camera" in m for m in fit.issues), fit.issues
    assert any(m.startswith("keypoints_2d: no visible keypoint (frame 1") for m in fit.issues), fit.issues


def test_keypoints_of_weight_0_do_not_support_a_fit(hand, truth, cams):
    """Keypoints whose terms all have weight 0 leave the free angles to the prior: such a fit
    (the root known) was reported converged and consistent. One of 3-D and 2-D keypoints of
    positive weight is enough."""
    kp = np.asarray(hand.kinematics(truth).keypoints)
    uv = np.asarray(project(cams[0], jnp.asarray(kp))[0])
    for w3, w2 in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
        obs = Observations(keypoints_3d=Keypoints3DObs(np.stack([kp, kp]), weight=w3, noise=0.001),
                           keypoints_2d=Keypoints2DObs(np.stack([uv, uv]), [cams[0]], weight=w2, noise=1.0))
        fit = fit_pose(hand, obs, max_steps=10, noise_rounds=1)
        if w3 == w2 == 0.0:
            assert not np.any(fit.converged) and not fit.consistent, (fit.converged, fit.issues)
            assert "keypoints_2d, keypoints_3d: weight 0; the keypoints do not enter the fit, whose answer is the prior's (frames 0, 1; 2 in all)" \
                in fit.issues, fit.issues
        else:
            assert np.all(fit.converged) and fit.consistent, (w3, w2, fit.issues)


@pytest.mark.parametrize("weight", [np.nan, -1.0, np.inf])
def test_nan_or_negative_weights_and_a_nan_root_are_refused(hand, truth, cams, weight):
    """Issue 13, item 17: a weight of NaN, inf or -1 and a NaN root are refused at construction
    (eagerly; under jit by eqx.error_if), not fitted into a NaN loss."""
    kp = hand.kinematics(truth).keypoints
    with pytest.raises(ValueError, match="Keypoints3DObs.weight: expected a finite, non-negative weight"):
        Keypoints3DObs(kp, weight=weight)
    with pytest.raises(ValueError, match="Keypoints2DObs.weight: expected a finite, non-negative weight"):
        Keypoints2DObs(project(cams[0], kp)[0], [cams[0]], weight=weight)
    with pytest.raises(ValueError, match="SilhouetteObs.weight: expected a finite, non-negative weight"):
        SilhouetteObs(np.zeros((1, S, S), bool), [cams[0]], weight=weight)
    root = np.eye(4)
    root[0, 3] = weight
    with pytest.raises(ValueError, match="Observations.root: contains NaN or inf" if not np.isfinite(weight) else "rigid"):
        Observations(keypoints_3d=Keypoints3DObs(kp), root=root if not np.isfinite(weight) else root * 2)

    @jax.jit
    def traced(r):
        return Observations(keypoints_3d=Keypoints3DObs(kp), root=r).root

    with pytest.raises(Exception, match="Observations.root: contains NaN or inf"):
        traced(jnp.asarray(root) * jnp.nan)
