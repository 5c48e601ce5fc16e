"""End-to-end fitting of K, W (and A, c, θ₀) with optimistix: the data, the compressed residual,
the report on what the data determine, and the batch over subjects and devices."""

import os
import subprocess
import sys
import textwrap

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx
import pytest

from gradcheck import check_jvp
from jaxhand.dynamics import default_dynamics, handset_dynamics
from jaxhand.equilibrium import complete_posture, natural_posture
from jaxhand.fitting.fit import fit_dynamics, fit_dynamics_batch
from jaxhand.fitting.parametrisation import DynamicsParametrisation
from jaxhand.fitting.posture_data import (
    PostureData,
    can_compress,
    compress_postures,
    compressed_residuals,
    fitting_loss,
    posture_residuals,
    predict_postures,
)
from jaxhand.fitting.synthetic import sample_dynamics, sample_postures
from jaxhand.skeleton import DOF_NAMES

N = 200  # postures per data set (one compilation serves every test with this shape)


@pytest.fixture(scope="module")
def ref():
    return handset_dynamics()


@pytest.fixture(scope="module")
def truth(ref):
    # A subject: springs and gains log-normal around the defaults, the coupling lines known.
    return sample_dynamics(ref, jax.random.key(1), slope_spread=0.0)


def _driven(dyn, n, seed, tau=False):
    """Postures with about 30% of the angles driven to random values, the rest observed."""
    rng = np.random.default_rng(seed)
    known = rng.random((n, 25)) < 0.3
    values = rng.uniform(-0.2, 1.0, (n, 25))
    tau_hat = jnp.asarray(rng.normal(size=(n, 25))) if tau else None
    theta = complete_posture(dyn, jnp.asarray(known), jnp.asarray(values), tau_hat)
    return PostureData(tau_hat, theta, known_mask=jnp.asarray(known), known_values=jnp.asarray(values))


def _with(dyn, **leaves):
    return eqx.tree_at(lambda d: tuple(getattr(d, k) for k in leaves), dyn, tuple(leaves.values()))


def test_posture_model_is_the_core_solve(truth):
    tau, _, _ = sample_postures(truth, 20, jax.random.key(0))
    data = PostureData(tau, jnp.zeros((20, 25)))
    np.testing.assert_array_equal(np.asarray(predict_postures(truth, data)), np.asarray(natural_posture(truth, tau)))
    data = _driven(truth, 20, 0, tau=True)
    want = complete_posture(truth, data.known_mask, data.known_values, data.tau_hat)
    np.testing.assert_array_equal(np.asarray(predict_postures(truth, data)), np.asarray(want))
    # one posture at a time (fit_dynamics_batch's sharded path on CPU): the same numbers
    np.testing.assert_allclose(np.asarray(predict_postures(truth, data, sequential=True)), np.asarray(want), atol=1e-13)


def test_float32_predictions_and_loss(truth):
    # Users run float32: the posture model and the loss keep to float32 rounding.
    tau, theta, _ = sample_postures(truth, 20, jax.random.key(12), noise_deg=1.0)
    f32 = jax.tree.map(lambda x: x.astype(jnp.float32), truth)
    data32 = PostureData(tau.astype(jnp.float32), theta.astype(jnp.float32))
    pred = predict_postures(f32, data32)
    assert pred.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(pred), np.asarray(natural_posture(truth, tau)), atol=2e-5)
    loss32 = float(fitting_loss(f32, data32))
    np.testing.assert_allclose(loss32, float(fitting_loss(truth, PostureData(tau, theta))), rtol=1e-3)
    g = jax.grad(lambda k: fitting_loss(_with(f32, stiffness=k), data32))(f32.stiffness)
    assert g.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize("kind", ["natural", "driven", "zero"])
def test_residual_derivatives_match_finite_differences(truth, kind):
    """Random-direction JVP and VJP checks (float64) of the residuals in every leaf of the
    Dynamics, θ₀ included: known inputs with missing angles, driven angles, and at θ = 0."""
    rng = np.random.default_rng(3)
    dyn = _with(truth, offset=truth.offset + 0.05, rest=jnp.asarray(rng.uniform(0.0, 0.3, 25)))
    if kind == "natural":
        tau, theta, _ = sample_postures(truth, 12, jax.random.key(2), noise_deg=2.0)
        mask = np.ones((12, 25), bool)
        mask[::3, 5] = False
        theta = np.asarray(theta).copy()
        theta[~mask] = np.nan  # missing angles never enter the residuals
        data = PostureData(tau, theta, jnp.asarray(mask))
        assert np.all(np.asarray(posture_residuals(dyn, data))[~mask] == 0)
    elif kind == "driven":
        d = _driven(truth, 12, 3, tau=True)
        data = PostureData(d.tau_hat, d.theta + 0.01, d.observed_mask, d.known_mask, d.known_values)
    else:  # no inputs, no intercepts, springs at rest at 0: every posture is θ = 0
        dyn = truth
        data = PostureData(jnp.zeros((4, 25)), jnp.zeros((4, 25)))
        np.testing.assert_array_equal(np.asarray(predict_postures(dyn, data)), 0.0)

    def residuals(args):
        k, w, a, c, r = args
        return posture_residuals(_with(dyn, stiffness=k, gains=w, coupling=a, offset=c, rest=r), data)

    args = (dyn.stiffness, dyn.gains, dyn.coupling, dyn.offset, dyn.rest)
    check_jvp(residuals, args, seed=4, n_dirs=3, rtol=1e-6, atol=1e-6)


def test_compressed_residual_has_same_loss_normal_matrix_and_gradient(ref, truth):
    # Fully observed known-input data: the solver sees 51x25 residuals instead of n x 25, with
    # the same loss, JᵀJ and Jᵀr at every parameter value (here with c and θ₀ fitted too).
    tau, theta, _ = sample_postures(truth, 60, jax.random.key(22), noise_deg=2.0)
    data = PostureData(tau, theta)
    assert can_compress(data)
    assert not can_compress(PostureData(tau[:40], theta[:40]))
    assert not can_compress(PostureData(tau, theta.at[0, 3].set(jnp.nan)))  # one angle missing
    init = _with(ref, offset=ref.offset + 0.03, rest=jnp.full(25, 0.1))
    param = DynamicsParametrisation.create(init, fit_offset=True, fit_rest=True)
    y = param.pack(init) + 0.1 * jax.random.normal(jax.random.key(23), (param.n_params,))
    rows = compress_postures(data)

    @jax.jit
    def both(y):
        def full(y):
            return posture_residuals(param.unpack(y, init), data).reshape(-1)

        def small(y):
            return compressed_residuals(param.unpack(y, init), rows).reshape(-1)

        return full(y), small(y), jax.jacfwd(full)(y), jax.jacfwd(small)(y)

    r_full, r_small, j_full, j_small = both(y)
    assert r_small.shape == (51 * 25,)
    np.testing.assert_allclose(float(jnp.sum(r_small**2)), float(jnp.sum(r_full**2)), rtol=1e-10)
    jtj = j_full.T @ j_full
    np.testing.assert_allclose(j_small.T @ j_small, jtj, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(jtj))))
    jtr = j_full.T @ r_full
    np.testing.assert_allclose(j_small.T @ r_small, jtr, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(jtr))))


def test_noise_free_recovers_truth(ref, truth):
    tau, theta, _ = sample_postures(truth, N, jax.random.key(4))
    out = fit_dynamics(ref, PostureData(tau, theta))
    assert bool(out.converged) and out.result == optx.RESULTS.successful and out.status == "converged"
    assert bool(out.identifiable) and int(out.report.rank) == 43 == int(out.report.n_params)
    np.testing.assert_allclose(np.asarray(out.dynamics.stiffness), np.asarray(truth.stiffness), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out.dynamics.gains), np.asarray(truth.gains), rtol=1e-6)
    assert float(out.loss) < 1e-16 and int(out.n_steps) > 1
    assert np.all(np.asarray(out.residual_rms) < 1e-8)
    assert out.report.flagged() == []
    assert out.report.summary().splitlines()[-1] == "  none"


def test_noisy_fit_accuracy_worst_dof_and_report(ref, truth):
    # 200 postures with 2 degrees of angle noise.
    tau, theta, _ = sample_postures(truth, N, jax.random.key(5), noise_deg=2.0)
    out = fit_dynamics(ref, PostureData(tau, theta), threshold=0.05)
    assert bool(out.converged)
    k_err = np.abs(np.asarray(out.dynamics.stiffness / truth.stiffness) - 1)
    w_err = np.abs(np.asarray(out.dynamics.gains / truth.gains) - 1)
    assert np.median(k_err) < 0.05
    assert np.median(w_err) < 0.10
    # Held-out inputs: natural postures within 0.5 degrees RMS of the truth.
    tau_new, _, theta_new = sample_postures(truth, N, jax.random.key(6))
    rms = np.rad2deg(np.sqrt(np.mean((np.asarray(natural_posture(out.dynamics, tau_new)) - np.asarray(theta_new)) ** 2)))
    assert rms < 0.5
    # The residual RMS per DOF is the noise.
    np.testing.assert_allclose(np.rad2deg(np.asarray(out.residual_rms)), 2.0, rtol=0.25)
    # The worst DOF is reported, and the report is honest about it: every error lies within a
    # few standard errors, and every parameter off by more than twice the threshold is flagged.
    name, err = out.worst_dof(truth)
    assert name in DOF_NAMES and err == pytest.approx(k_err.max())
    pair, werr = out.worst_dof(truth, "gains")
    assert pair == "-".join(truth.pair_names[int(np.argmax(w_err))]) and werr == pytest.approx(w_err.max())
    with pytest.raises(ValueError, match=r"^truth.gains: expected shape \(18,\) like the fit's \(the same couplings\), got \(21,\)"):
        out.worst_dof(default_dynamics(), "gains")  # NumPy's 'operands could not be broadcast' before
    with pytest.raises(ValueError, match="^what: expected 'stiffness' or 'gains', got 'offset'"):
        out.worst_dof(truth, "offset")  # pyright: ignore[reportArgumentType]
    se = np.asarray(out.report.std_error)
    err_all = np.concatenate([k_err, w_err])
    assert np.all(err_all < 4 * se + 1e-3)
    flagged = set(out.report.flagged())
    names = out.report.names
    assert {names[i] for i in np.flatnonzero(err_all > 0.1)} <= flagged
    assert out.report.worst()[0] in flagged
    assert out.report.worst("W[")[0].startswith("W[")
    with pytest.raises(ValueError, match=r"^prefix: no parameter name starts with 'slope\['; the names start with one of \['K\[', 'W\['\]"):
        out.report.worst("slope[")  # fit_coupling=False: Python's 'max() arg is an empty sequence' before
    # a batch's report (fit_dynamics_batch): NumPy's 'truth value of an array with more than one
    # element is ambiguous' and 'only length-1 arrays can be converted' before
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), out.report)
    for what in ("flagged", "worst", "summary"):
        with pytest.raises(ValueError, match=rf"^Identifiability.{what}: expected the report of one subject, got a batch of shape \(2,\)"):
            getattr(batch, what)()
    assert jax.tree.map(lambda x: x[1], batch).flagged() == out.report.flagged()
    assert 1.8 < np.rad2deg(float(out.report.noise_std)) < 2.2
    assert "flagged" in out.report.summary()


def test_rest_posture_held_fixed_and_fitted(ref):
    """A nonzero θ₀ enters every posture (rhs Kθ₀): held at its true value the fit recovers K
    and W exactly; held at 0 it cannot; with fit_rest=True it is recovered as well."""
    rest = jnp.asarray(np.random.default_rng(13).uniform(0.0, 0.4, 25))
    subject = _with(sample_dynamics(ref, jax.random.key(14), slope_spread=0.0), rest=rest)
    tau, theta, _ = sample_postures(subject, N, jax.random.key(15))
    data = PostureData(tau, theta)
    held = fit_dynamics(_with(ref, rest=rest), data)
    assert held.status == "converged" and float(held.loss) < 1e-16
    np.testing.assert_allclose(np.asarray(held.dynamics.stiffness), np.asarray(subject.stiffness), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(held.dynamics.gains), np.asarray(subject.gains), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(held.dynamics.rest), np.asarray(rest))
    assert float(fit_dynamics(ref, data).loss) > 1e-3  # θ₀ = 0 cannot explain these postures
    fitted = fit_dynamics(ref, data, fit_rest=True)
    assert fitted.status == "converged" and float(fitted.loss) < 1e-16
    assert len(fitted.report.names) == 25 + 18 + 25 and fitted.report.names[-1] == "rest[L4x]"
    np.testing.assert_allclose(np.asarray(fitted.dynamics.rest), np.asarray(rest), atol=1e-7)
    np.testing.assert_allclose(np.asarray(fitted.dynamics.stiffness), np.asarray(subject.stiffness), rtol=1e-6)


def test_fit_coupling_slopes_are_not_identifiable_and_report_says_so(ref):
    # Postures depend on H = K + AᵀWA only: 25 + m distinct entries for 25 + 2m parameters. A
    # fit of the coupling lines reproduces the postures exactly, but the slopes trade against
    # the stiffnesses: the Jacobian has rank 25 + m, and the fit must say so rather than pretend.
    truth = sample_dynamics(ref, jax.random.key(7), slope_spread=0.05)
    tau, theta, _ = sample_postures(truth, 60, jax.random.key(8))
    out = fit_dynamics(ref, PostureData(tau, theta), fit_coupling=True, noise_std=np.deg2rad(2.0))
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out.dynamics.coupling), axis=1), 1.0, atol=1e-12)
    tau_new, _, theta_new = sample_postures(truth, 50, jax.random.key(9))
    np.testing.assert_allclose(np.asarray(natural_posture(out.dynamics, tau_new)), np.asarray(theta_new), atol=1e-6)
    assert out.result == optx.RESULTS.successful  # the solver did its job...
    assert not bool(out.converged) and out.status == "not identifiable"  # ...on data that cannot decide
    assert int(out.report.rank) == 25 + ref.n_couplings < int(out.report.n_params)
    flagged = out.report.flagged()
    assert all(f"slope[{a}-{b}]" in flagged for a, b in ref.pair_names)


def _cannot_decide(truth, case):
    tau, theta, _ = sample_postures(truth, 50, jax.random.key(2))
    if case == "one posture":  # 25 residuals for 43 parameters
        return PostureData(tau[:1], theta[:1]), {}
    if case == "50 copies of one posture":
        return PostureData(jnp.repeat(tau[:1], 50, 0), jnp.repeat(theta[:1], 50, 0)), {}
    if case == "inputs on M2x only":  # every posture a multiple of one column of H⁻¹
        tau = jnp.zeros((50, 25)).at[:, DOF_NAMES.index("M2x")].set(jnp.linspace(-1.0, 1.0, 50))
        return PostureData(tau, natural_posture(truth, tau)), {}
    tau = jnp.zeros((50, 25))  # no inputs at all: every posture is 0, the Jacobian is 0
    return PostureData(tau, natural_posture(truth, tau)), {"gauge": "none"}


@pytest.mark.parametrize("case", ["one posture", "50 copies of one posture", "inputs on M2x only", "zero inputs"])
def test_data_that_cannot_determine_the_parameters_is_never_converged(ref, truth, case):
    """Issue 13, item 14: the solver succeeds (the fit reproduces the data exactly), but the
    data cannot determine K and W: rank and residual count say so, the standard errors are
    never ~0 or NaN over an unflagged parameter, and the summary never says "none"."""
    data, kw = _cannot_decide(truth, case)
    out = fit_dynamics(ref, data, **kw)
    rep = out.report
    assert not bool(out.converged) and not bool(out.identifiable) and out.status == "not identifiable"
    assert int(rep.rank) < int(rep.n_params) == 43
    flagged, se = np.asarray(rep.poorly_determined), np.asarray(rep.std_error)
    assert np.all(flagged[np.asarray(rep.undetermined)])
    # Only the stiffnesses of the DOF without couplings are determined by one posture
    # (K_i θ_i = τ̂_i): exactly so here, noise-free; every other parameter is flagged.
    determined = {n for n, f in zip(rep.names, flagged) if not f}
    assert determined <= {f"K[{n}]" for n in _ISOLATED}, determined
    if case != "50 copies of one posture":
        assert np.all(flagged)
    summary = rep.summary()
    assert summary.startswith("NOT IDENTIFIABLE") and "  none" not in summary
    if case == "one posture":
        assert int(rep.n_residuals) == 25 and not np.isfinite(float(rep.noise_std))
        assert "25 residuals for 43 free parameters" in summary and "cannot be estimated" in summary
    if case == "zero inputs":
        assert int(rep.rank) == 0 and np.all(np.isinf(se)) and float(rep.condition) == np.inf


# The components of the default coupling graph: each has its own scale without inputs.
_COMPONENTS = (
    ("T1x", "T2x", "T3x"),
    ("I2z", "M2z", "R2z", "L2z"),
    tuple(n for n in DOF_NAMES if n[1] in "234" and n[2] == "x" and n[0] != "T") + ("R1x", "L1x"),
)
_ISOLATED = ("T1z", "T2z", "I1x", "M1x")


def test_driven_angles_gauge_and_lm_forward_jacobian(ref, truth):
    # Without inputs only ratios are identifiable, within each set of DOF joined by couplings:
    # the geometric mean of K is held per component (the gauge), isolated DOF keep their K.
    # Regression for the LevenbergMarquardt + linear-solve trap (optimistix 0.1.0, lineax
    # 0.1.1: a lineax.linear_solve in the residual fails on the first step with the default
    # forward-mode Jacobian): the forward Jacobian through complete_posture's Cholesky solves
    # (with their own derivative rule) must take finite steps and converge.
    data = _driven(truth, 40, 10)
    out = fit_dynamics(ref, data, max_steps=100)
    assert bool(out.converged) and int(out.n_steps) > 1
    k_fit, k_true, k0 = (np.asarray(d.stiffness) for d in (out.dynamics, truth, ref))
    assert len({*_ISOLATED, *sum(_COMPONENTS, ())}) == 25
    for comp in _COMPONENTS:
        idx = [DOF_NAMES.index(n) for n in comp]
        ratio = k_fit[idx] / k_true[idx]
        np.testing.assert_allclose(ratio, ratio.mean(), rtol=1e-6)
        np.testing.assert_allclose(np.sum(np.log(k_fit[idx])), np.sum(np.log(k0[idx])), rtol=1e-10)
        gains = [k for k, (a, b) in enumerate(ref.pair_names) if a in comp]
        np.testing.assert_allclose(np.asarray(out.dynamics.gains / truth.gains)[gains], ratio.mean(), rtol=1e-6)
    iso = [DOF_NAMES.index(n) for n in _ISOLATED]
    np.testing.assert_allclose(k_fit[iso], k0[iso], rtol=1e-12)
    # A DOF-name gauge holds that stiffness; another optimistix solver with the reverse-mode
    # Jacobian gives the same ratios.
    gn = fit_dynamics(
        ref, data, gauge="I3x", solver=optx.GaussNewton(1e-10, 1e-10, linear_solver=lx.Normal(lx.Cholesky())), options={"jac": "bwd"}, max_steps=100
    )
    assert bool(gn.converged)
    i3 = DOF_NAMES.index("I3x")
    np.testing.assert_allclose(float(gn.dynamics.stiffness[i3]), float(ref.stiffness[i3]), rtol=1e-12)
    ratio = np.asarray(gn.dynamics.stiffness / out.dynamics.stiffness)
    np.testing.assert_allclose(ratio[[DOF_NAMES.index(n) for n in _COMPONENTS[2]]], ratio[i3], rtol=1e-6)


_BATCH_SCRIPT = textwrap.dedent(
    """
    import os
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp, numpy as np
    from jaxhand.dynamics import handset_dynamics
    from jaxhand.equilibrium import complete_posture
    from jaxhand.fitting import PostureData, fit_dynamics, fit_dynamics_batch, sample_dynamics, sample_postures
    assert len(jax.devices()) == 4
    ref = handset_dynamics()
    subjects = [sample_dynamics(ref, jax.random.key(20 + i), slope_spread=0.0) for i in range(8)]
    known = [PostureData(*sample_postures(s, 30, jax.random.key(30 + i), noise_deg=1.0)[:2]) for i, s in enumerate(subjects)]
    rng = np.random.default_rng(0)
    driven = []
    for s in subjects:
        mask, values = rng.random((30, 25)) < 0.3, rng.uniform(-0.2, 1.0, (30, 25))
        theta = complete_posture(s, jnp.asarray(mask), jnp.asarray(values))
        driven.append(PostureData(None, theta, known_mask=jnp.asarray(mask), known_values=jnp.asarray(values)))
    full = os.environ.get("BATCH_GRID") == "full"
    if not full:
        # 3 subjects on 2 devices (an uneven count: it hung too), known inputs and driven angles:
        # each subject's result equals its own fit_dynamics (so it depends neither on the other
        # subjects of its round nor on the padding)
        for datas in (known, driven):
            out = fit_dynamics_batch([ref] * 3, datas[:3], devices=jax.devices()[:2], max_steps=60)
            assert out.loss.shape == (3,) and bool(np.all(np.asarray(out.converged))), out.status
            print("driven" if datas is driven else "inputs", 2, "devices", 3, "subjects:", out.status, flush=True)
            for i in range(3):
                one = fit_dynamics(ref, datas[i], max_steps=60)
                assert one.status == "converged"
                np.testing.assert_allclose(np.asarray(out.dynamics.stiffness[i]), np.asarray(one.dynamics.stiffness), rtol=1e-7)
        print("ok")
        raise SystemExit
    k = {}
    meshes = ((4, known), (2, known), (4, driven))
    for nd, datas in meshes:
        for s in (nd, 2 * nd, nd + 1):  # 1, 2 and an uneven count of subjects per device
            out = fit_dynamics_batch([ref] * s, datas[:s], devices=jax.devices()[:nd], max_steps=60)
            assert out.loss.shape == (s,) and bool(np.all(np.asarray(out.converged))), out.status
            k[datas is driven, nd, s] = np.asarray(out.dynamics.stiffness)
            print("driven" if datas is driven else "inputs", nd, "devices", s, "subjects:", out.status, flush=True)
    # a subject's fit depends neither on the others in its round, nor on the padding, nor on the mesh
    for d, nd in ((False, 4), (False, 2), (True, 4)):
        np.testing.assert_allclose(k[d, nd, nd + 1][:nd], k[d, nd, nd], rtol=1e-7)
        np.testing.assert_allclose(k[d, nd, 2 * nd][:nd], k[d, nd, nd], rtol=1e-7)
        np.testing.assert_allclose(k[d, nd, nd + 1][nd], k[d, nd, 2 * nd][nd], rtol=1e-7)
    np.testing.assert_allclose(k[False, 2, 4], k[False, 4, 4], rtol=1e-7)
    # and equals the subject's own fit_dynamics
    one = fit_dynamics(ref, known[2], max_steps=60)
    assert one.status == "converged"
    np.testing.assert_allclose(k[False, 2, 3][2], np.asarray(one.dynamics.stiffness), rtol=1e-7)
    print("ok")
    """
)


@pytest.mark.parametrize("grid", ["small", pytest.param("full", marks=pytest.mark.slow)])
def test_batch_over_more_subjects_than_devices_finishes(grid):
    """Issue 13, item 16: 8 subjects on 4 devices (or 4 on 2) hung: jaxlib's CPU LAPACK kernels
    wait on the host thread pool that the other devices' solver loops held. 1, 2 and an uneven
    count of subjects per device on meshes of 4 and 2 virtual devices (known inputs; driven
    angles, which hung even at one subject per device), in a fresh process with its own device
    count and a timeout, so that a hang fails the test. Each subject's result equals its own
    `fit_dynamics`. The default run checks 3 subjects on 2 devices (the uneven count hung too),
    each against its own `fit_dynamics`; the slow set the whole grid."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"} | {"BATCH_GRID": grid}
    proc = subprocess.run([sys.executable, "-c", _BATCH_SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    assert proc.stdout.strip().endswith("ok")


@pytest.mark.slow
def test_vmapped_batch_without_sharding(ref):
    subjects = [sample_dynamics(ref, jax.random.key(40 + i), slope_spread=0.0) for i in range(3)]
    datas = [PostureData(*sample_postures(s, N, jax.random.key(50 + i), noise_deg=1.0)[:2]) for i, s in enumerate(subjects)]
    a = fit_dynamics_batch([ref] * 3, datas, shard=False)
    b = fit_dynamics_batch([ref] * 3, datas, shard=True)
    np.testing.assert_allclose(np.asarray(a.dynamics.stiffness), np.asarray(b.dynamics.stiffness), rtol=1e-9)


def test_bad_inputs(ref, truth):
    tau, theta, _ = sample_postures(truth, 10, jax.random.key(11))
    data = PostureData(tau, theta)
    bad = _with(ref, stiffness=ref.stiffness.at[3].set(0.0))
    with pytest.raises(ValueError, match=r"initial.stiffness must be positive and finite.*T2z"):
        fit_dynamics(bad, data)
    bad = _with(ref, stiffness=ref.stiffness.at[0].set(-1.0))
    with pytest.raises(ValueError, match="initial.stiffness must be positive"):
        fit_dynamics_batch([ref, bad], [data, data])
    with pytest.raises(ValueError, match="initial.gains must be positive"):
        fit_dynamics(_with(ref, gains=ref.gains.at[0].set(0.0)), data)
    with pytest.raises(ValueError, match="initial.rest must be finite"):
        fit_dynamics(_with(ref, rest=ref.rest.at[0].set(jnp.nan)), data)
    with pytest.raises(ValueError, match="data arrays of different lengths"):
        PostureData(tau[:9], theta)
    with pytest.raises(ValueError, match="data arrays of different lengths"):
        PostureData(tau, theta, jnp.ones((9, 25), bool))
    with pytest.raises(ValueError, match="needs tau_hat"):
        PostureData(None, theta)
    with pytest.raises(ValueError, match="known_mask and known_values must be given together"):
        PostureData(None, theta, known_mask=jnp.ones((10, 25), bool))
    with pytest.raises(ValueError, match="observed_mask: expected a boolean array"):
        PostureData(tau, theta, jnp.ones((10, 25)))
    with pytest.raises(ValueError, match=r"theta: expected shape \(..., n, 25\)"):
        PostureData(tau[:, :24], theta[:, :24])
    with pytest.raises(ValueError, match="no observed angles"):
        fit_dynamics(ref, PostureData(tau, jnp.full((10, 25), jnp.nan)))
    with pytest.raises(ValueError, match="gauge: expected"):
        fit_dynamics(ref, data, gauge="median")
    with pytest.raises(ValueError, match="solver: expected an optimistix least-squares solver"):
        fit_dynamics(ref, data, solver="lm")
    with pytest.raises(ValueError, match=r"datas: expected a PostureData with arrays \(s=2, n, 25\)"):
        fit_dynamics_batch([ref, ref], data)
    # lists of subjects that do not stack: NumPy's 'all input arrays must have the same shape'
    # and JAX's 'pytree structure error' before, naming neither argument nor subject
    with pytest.raises(ValueError, match=r"^datas\[1\]: expected arrays of shape \(10, 25\) like datas\[0\] .*got \(9, 25\)"):
        fit_dynamics_batch([ref, ref], [data, PostureData(tau[:9], theta[:9])])
    driven = PostureData(None, theta, known_mask=jnp.zeros((10, 25), bool).at[:, 0].set(True), known_values=theta)
    with pytest.raises(ValueError, match=r"^datas\[1\]: expected the structure of datas\[0\] \(PostureData"):
        fit_dynamics_batch([ref, ref], [data, driven])
    with pytest.raises(ValueError, match=r"^initials\[1\]: expected the structure of initials\[0\] \(Dynamics with the same coupling pairs"):
        fit_dynamics_batch([ref, default_dynamics()], [data, data])
    with pytest.raises(ValueError, match="data: expected a PostureData, got str .*fit_dynamics_silhouettes"):
        fit_dynamics(ref, "silhouettes")
    # several subjects' Dynamics stacked: NumPy's concatenate error ("(25, 25), (2, 18)") before
    with pytest.raises(ValueError, match=r"initial: expected one hand's Dynamics \(stiffness \(25,\)\), got stiffness of shape \(2, 25\)"):
        fit_dynamics(jax.tree.map(lambda a: jnp.stack([a, a]), ref), data)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"rtol": -1.0}, "rtol: expected a finite number >= 0"),
        ({"atol": -1.0}, "atol: expected a finite number >= 0"),
        ({"rtol": float("nan")}, "rtol: expected a finite number >= 0"),
        ({"max_steps": 0}, "max_steps: expected a positive integer"),
        ({"max_steps": -1}, "max_steps: expected a positive integer"),
        ({"max_steps": 2.5}, "max_steps: expected a positive integer"),
        ({"noise_std": -1.0}, "noise_std: expected a finite angle > 0"),
        ({"noise_std": 0.0}, "noise_std: expected a finite angle > 0"),
        ({"threshold": float("nan")}, "threshold: expected a finite number > 0"),
        ({"threshold": -0.1}, "threshold: expected a finite number > 0"),
    ],
)
def test_invalid_settings_are_refused(ref, kwargs, message):
    """Issue 13, item 15: settings that would stop at the start, run every step or report
    nonsense are refused before any work (fit_dynamics and fit_dynamics_batch)."""
    tau, theta, _ = sample_postures(ref, 10, jax.random.key(11))
    data = PostureData(tau, theta)
    with pytest.raises(ValueError, match=message):
        fit_dynamics(ref, data, **kwargs)
    with pytest.raises(ValueError, match=message):
        fit_dynamics_batch([ref, ref], [data, data], **kwargs)


def test_the_anchor_is_a_weak_pull_and_bad_weights_are_refused(ref):
    """`fit_dynamics(anchor=)` adds ``anchor·(y − y₀)`` to what the solver sees: on data that
    determine every parameter, the track fit's anchor (`ANCHOR`) moves the fit by well under
    1%, the loss and the report stay the data's; a weight that is not a finite number >= 0 is
    named."""
    from jaxhand.fitting.track_dynamics import ANCHOR

    tau, theta, _ = sample_postures(ref, 40, jax.random.key(11))
    truth = eqx.tree_at(lambda d: d.stiffness, ref, 1.3 * ref.stiffness)
    data = PostureData(tau, natural_posture(truth, tau))
    plain, anchored = fit_dynamics(ref, data), fit_dynamics(ref, data, anchor=ANCHOR)
    ratio = np.asarray(anchored.dynamics.stiffness) / np.asarray(plain.dynamics.stiffness)
    assert np.abs(ratio - 1).max() < 1e-2 and bool(anchored.converged)
    assert float(anchored.loss) < 1e-8 and np.asarray(anchored.report.std_error).shape == np.asarray(plain.report.std_error).shape
    strong = fit_dynamics(ref, data, anchor=10.0)  # a pull that outweighs the data keeps the start
    assert np.abs(np.asarray(strong.dynamics.stiffness) / np.asarray(ref.stiffness) - 1).max() < 0.1
    for bad in (-1e-3, float("nan"), float("inf"), "1e-3", True):
        with pytest.raises(ValueError, match="anchor: expected a finite weight >= 0"):
            fit_dynamics(ref, data, anchor=bad)
        with pytest.raises(ValueError, match="anchor: expected a finite weight >= 0"):
            fit_dynamics_batch([ref, ref], [data, data], anchor=bad)
    batch = fit_dynamics_batch([ref, ref], [data, data], anchor=10.0, shard=False)  # each subject as its own fit
    np.testing.assert_allclose(np.asarray(batch.dynamics.stiffness)[1], np.asarray(strong.dynamics.stiffness), rtol=1e-6)


def test_nan_inputs_or_driven_angles_raise_instead_of_a_nan_loss(ref):
    """Issue 13, item 15: NaN in tau_hat or in a driven angle is an error naming the field and
    the first bad entry (eagerly), or an eqx.error_if under jit; NaN where an angle is not
    driven (or not observed) is ignored, as documented."""
    tau, theta, _ = sample_postures(ref, 10, jax.random.key(11))
    with pytest.raises(ValueError, match=r"PostureData.tau_hat contains NaN or inf \(1 entries; the first at posture 3, T3x\)"):
        PostureData(tau.at[3, 4].set(jnp.nan), theta)
    known = jnp.zeros((10, 25), bool).at[:, 0].set(True)
    with pytest.raises(ValueError, match="PostureData.known_values contains NaN or inf where known_mask is True"):
        PostureData(None, theta, known_mask=known, known_values=theta.at[2, 0].set(jnp.inf))
    ok = PostureData(None, theta, known_mask=known, known_values=theta.at[2, 5].set(jnp.nan))
    assert float(ok.known_values[2, 5]) == 0.0
    with pytest.raises(ValueError, match="PostureData.theta contains NaN or inf where observed_mask is True"):
        PostureData(tau, theta.at[0, 0].set(jnp.nan), jnp.ones((10, 25), bool))
    # an inf is a corrupt angle, not a missing one (it was read as missing, and fitted around)
    with pytest.raises(ValueError, match=r"theta contains NaN or inf \(inf; NaN marks an angle not observed\) \(1 entries; the first at posture 0"):
        PostureData(tau, theta.at[0, 0].set(jnp.inf))
    assert not bool(PostureData(tau, theta.at[0, 0].set(jnp.nan)).observed_mask[0, 0])

    @eqx.filter_jit
    def build(t):
        return PostureData(t, theta).tau_hat

    with pytest.raises(Exception, match="PostureData.tau_hat contains NaN or inf"):
        build(tau.at[0, 0].set(jnp.nan))


def test_unpacked_springs_and_gains_stay_positive_and_finite_whatever_the_step():
    """An undamped Gauss-Newton step once threw a log-spring to about -1000 on the calibrated
    default: K became exactly 0 and the equilibrium solve raised mid-fit. Unpacking holds the
    log-parameters within LOG_BOUND, so the fit can finish and report its status."""
    from jaxhand.fitting.parametrisation import LOG_BOUND

    ref = default_dynamics()
    param = DynamicsParametrisation.create(ref)
    y = jnp.asarray(param.pack(ref))
    for big in (-1e3, 1e3):
        dyn = param.unpack(jnp.full_like(y, big), ref)
        for leaf in (dyn.stiffness, dyn.gains):
            assert bool(jnp.all(jnp.isfinite(leaf) & (leaf > 0)))
        assert float(jnp.log(dyn.stiffness).max()) <= LOG_BOUND + 1e-9
    np.testing.assert_allclose(np.asarray(param.pack(param.unpack(y, ref))), np.asarray(y), atol=1e-12)
