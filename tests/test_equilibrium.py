"""The paper's equation (7) with θ₀ = 0: these tests use `handset_dynamics()`, whose springs rest
at 0 (the calibrated default rests at a curled posture: tests/test_prior.py)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize

import jaxhand as jh
from gradcheck import check_jvp
from jaxhand.skeleton import DOF_NAMES


@pytest.fixture(scope="module")
def dyn():
    d = jh.handset_dynamics()
    # a nonzero intercept on every line exercises c as well
    return eqx.tree_at(lambda d: d.offset, d, jnp.linspace(-0.05, 0.05, d.n_couplings))


def _hessian_rhs(dyn, tau):
    k, a, w, c, r = (np.asarray(x) for x in (dyn.stiffness, dyn.coupling, dyn.gains, dyn.offset, dyn.rest))
    return np.diag(k) + a.T @ np.diag(w) @ a, tau + a.T @ (w * c) + k * r


def test_natural_posture_solves_equation_7(dyn):
    tau = np.random.default_rng(0).normal(size=(50, 25))
    theta = np.asarray(jh.natural_posture(dyn, jnp.asarray(tau)))
    h, b = _hessian_rhs(dyn, tau)
    assert np.abs(theta @ h - b).max() < 1e-10
    # equilibrium of forces: spring force balances direct input plus inner force
    spring = theta * np.asarray(dyn.stiffness)
    np.testing.assert_allclose(spring, tau + np.asarray(jh.dynamics.inner_force(dyn, jnp.asarray(theta))), atol=1e-10)


def test_inner_force_is_minus_energy_gradient_and_paper_form_at_zero_offset():
    dyn = jh.handset_dynamics()
    theta = jnp.asarray(np.random.default_rng(1).normal(size=25))
    grad = jax.grad(jh.dynamics.inner_energy, 1)(dyn, theta)
    np.testing.assert_allclose(np.asarray(jh.dynamics.inner_force(dyn, theta)), -np.asarray(grad), atol=1e-12)
    a, w = np.asarray(dyn.coupling), np.asarray(dyn.gains)
    np.testing.assert_allclose(np.asarray(jh.dynamics.inner_force(dyn, theta)), -(a.T @ np.diag(w) @ a) @ np.asarray(theta), atol=1e-12)


def test_complete_posture_holds_known_and_equals_schur_complement(dyn):
    rng = np.random.default_rng(2)
    tau = rng.normal(size=25) * 0.3
    for _ in range(3):
        mask = rng.random(25) < 0.4
        values = rng.uniform(-0.5, 1.0, 25)
        theta = np.asarray(jh.complete_posture(dyn, jnp.asarray(mask), jnp.asarray(np.where(mask, values, np.nan)), jnp.asarray(tau)))
        assert np.array_equal(theta[mask], values[mask])
        h, b = _hessian_rhs(dyn, tau)
        f, k = ~mask, mask
        schur = np.linalg.solve(h[np.ix_(f, f)], b[f] - h[np.ix_(f, k)] @ values[k])
        np.testing.assert_allclose(theta[f], schur, atol=1e-12)


def test_complete_posture_one_compilation_for_any_mask(dyn):
    solve = jax.jit(jh.complete_posture)
    rng = np.random.default_rng(3)
    for _ in range(3):
        solve(dyn, jnp.asarray(rng.random(25) < 0.5), jnp.asarray(rng.normal(size=25)))
    assert solve._cache_size() == 1
    batch = jax.vmap(jh.complete_posture, in_axes=(None, 0, 0))(dyn, jnp.asarray(rng.random((4, 25)) < 0.5), jnp.asarray(rng.normal(size=(4, 25))))
    assert batch.shape == (4, 25)


def test_single_input_moves_coupled_dofs_with_signs_of_A():
    dyn = jh.handset_dynamics()  # lines through the origin with positive slopes
    for name in ("M2x", "I3x", "T2x"):
        theta = np.asarray(jh.natural_posture(dyn, jh.direct_inputs({name: 1.0})))
        i = jh.dof_index(name)
        assert theta[i] > 0
        for (a, b) in dyn.pair_names:
            if name in (a, b):
                other = jh.dof_index(b if a == name else a)
                assert theta[other] > 1e-3, (name, a, b)
        # a negative input mirrors it exactly (linearity)
        np.testing.assert_allclose(np.asarray(jh.natural_posture(dyn, -jh.direct_inputs({name: 1.0}))), -theta, atol=1e-14)


def _kkt_violation(h, b, theta, lo, hi, known=None):
    g = h @ theta - b
    free = np.ones(25, bool) if known is None else ~known
    at_lo, at_hi = np.isclose(theta, lo, atol=1e-12), np.isclose(theta, hi, atol=1e-12)
    viol = np.where(free & ~at_lo & ~at_hi, np.abs(g), 0.0)
    viol = np.maximum(viol, np.where(free & at_lo, np.maximum(-g, 0), 0))
    viol = np.maximum(viol, np.where(free & at_hi, np.maximum(g, 0), 0))
    return viol.max()


def test_limits_respected_and_box_minimum_is_exact():
    dyn = jh.handset_dynamics()
    limits = jh.default_limits()
    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    rng = np.random.default_rng(4)
    tau = rng.normal(size=(20, 25)) * 2.0
    theta = np.asarray(jh.natural_posture(dyn, jnp.asarray(tau), limits=limits))
    assert np.all(theta >= lo - 1e-12) and np.all(theta <= hi + 1e-12)
    h = np.asarray(dyn.hessian())
    clamped = 0
    for t, th in zip(tau, theta):
        assert _kkt_violation(h, t, th, lo, hi) < 1e-10
        clamped += np.sum(np.isclose(th, lo) | np.isclose(th, hi))
    assert clamped > 20  # the inputs were large enough to hit many limits
    # an independent solver of the same bounded problem
    ref = scipy.optimize.minimize(
        lambda x: 0.5 * x @ h @ x - tau[0] @ x, np.clip(np.zeros(25), lo, hi), jac=lambda x: h @ x - tau[0],
        bounds=list(zip(lo, hi)), method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 10000},
    )
    np.testing.assert_allclose(theta[0], ref.x, atol=1e-5)


def test_inactive_limits_change_nothing(dyn):
    tau = jnp.asarray(np.random.default_rng(5).normal(size=(5, 25)) * 0.05)
    wide = jh.JointLimits(jnp.full(25, -10.0), jnp.full(25, 10.0))
    np.testing.assert_allclose(np.asarray(jh.natural_posture(dyn, tau, limits=wide)), np.asarray(jh.natural_posture(dyn, tau)), atol=1e-13)
    mask, values = jh.known_angles({"M2x": 0.3, "T2x": 0.2})
    np.testing.assert_allclose(
        np.asarray(jh.complete_posture(dyn, mask, values, limits=wide)), np.asarray(jh.complete_posture(dyn, mask, values)), atol=1e-13
    )


def test_complete_posture_with_limits_holds_known_even_outside_limits():
    dyn, limits = jh.handset_dynamics(), jh.default_limits()
    mask, values = jh.known_angles({"M2x": 1.55, "M3x": 1.7, "I2x": -0.7})  # I2x beyond its -30 deg
    theta = np.asarray(jh.complete_posture(dyn, mask, values, limits=limits))
    m = np.asarray(mask)
    np.testing.assert_array_equal(theta[m], np.asarray(values)[m])
    lo, hi = np.asarray(limits.lower), np.asarray(limits.upper)
    assert np.all(theta[~m] >= lo[~m] - 1e-12) and np.all(theta[~m] <= hi[~m] + 1e-12)
    b = np.asarray(dyn.rhs(jnp.zeros(25)))
    assert _kkt_violation(np.asarray(dyn.hessian()), b, theta, lo, hi, known=m) < 1e-10


def _leaves(dyn):
    return (dyn.stiffness, dyn.gains, dyn.coupling, dyn.offset, dyn.rest)


def _with_leaves(dyn, leaves):
    return eqx.tree_at(lambda d: (d.stiffness, d.gains, d.coupling, d.offset, d.rest), dyn, tuple(leaves))


_TEMPLATE = jh.handset_dynamics()
_MASK, _VALUES = jh.known_angles({"M2x": 0.6, "T3x": 0.3})
_LIMITS = jh.default_limits()


def _natural(args):
    leaves, tau = args
    return jh.natural_posture(_with_leaves(_TEMPLATE, leaves), tau)


def _natural_limited(args):
    leaves, tau = args
    return jh.natural_posture(_with_leaves(_TEMPLATE, leaves), tau, limits=_LIMITS)


def _completed(args):
    leaves, values, tau = args
    return jh.complete_posture(_with_leaves(_TEMPLATE, leaves), _MASK, values, tau)


def _completed_limited(args):
    leaves, values, tau = args
    return jh.complete_posture(_with_leaves(_TEMPLATE, leaves), _MASK, values, tau, limits=_LIMITS)


def _weighted(args):
    leaves, tau, q = args
    return jh.equilibrium.weighted_natural_posture(_with_leaves(_TEMPLATE, leaves), tau, q)


@pytest.mark.parametrize("point", ["zero", "generic", "on_limits", "generic_limits"])
def test_gradients_match_finite_differences(dyn, point):
    """Every leaf of Dynamics (θ₀ included), τ̂ and the known angles: at θ = 0 (no inputs, no
    intercepts, springs at rest at 0), at a generic point, pressed onto the limits at 0 (PIP and
    DIP flexion held at their lower bound 0 by negative inputs), and with limits active at a
    generic point."""
    rng = np.random.default_rng(6)
    d = eqx.tree_at(lambda d: d.rest, dyn, jnp.asarray(rng.uniform(0.0, 0.3, 25)))
    tau = jnp.asarray(rng.normal(size=(3, 25)) * 1.5)
    if point == "zero":
        d, tau = jh.handset_dynamics(), jnp.zeros((3, 25))
        np.testing.assert_array_equal(np.asarray(jh.natural_posture(d, tau)), 0.0)
    if point == "on_limits":
        d = jh.handset_dynamics()
        at_zero = np.asarray(_LIMITS.lower) == 0
        tau = jnp.asarray(np.where(at_zero, -0.5, 0.0) * np.ones((3, 1)))
        theta = np.asarray(jh.natural_posture(d, tau, limits=_LIMITS))
        assert np.all(theta[:, at_zero] == 0.0)  # on the bound
    limited = point in ("on_limits", "generic_limits")
    if point == "generic_limits":
        theta = np.asarray(jh.natural_posture(d, tau, limits=_LIMITS))
        assert np.any(theta == np.asarray(_LIMITS.lower)) or np.any(theta == np.asarray(_LIMITS.upper))
    check_jvp(_natural_limited if limited else _natural, (_leaves(d), tau), seed=1)
    check_jvp(_completed_limited if limited else _completed, (_leaves(d), _VALUES, tau), seed=2)


def test_weighted_natural_posture_and_its_structured_jvp(dyn):
    """q = 1 is natural_posture; the form is linear in (τ̂, q); its JVP in every argument
    (θ₀ and q included) matches finite differences, at θ = 0 too."""
    rng = np.random.default_rng(8)
    d = eqx.tree_at(lambda d: d.rest, dyn, jnp.asarray(rng.uniform(-0.2, 0.4, 25)))
    tau = jnp.asarray(rng.normal(size=(6, 25)))
    q = jnp.asarray(rng.uniform(0.5, 1.5, 6))
    weighted = jh.equilibrium.weighted_natural_posture
    np.testing.assert_allclose(np.asarray(weighted(d, tau, 1.0)), np.asarray(jh.natural_posture(d, tau)), atol=1e-13)
    h, _ = _hessian_rhs(d, np.asarray(tau))
    bias = np.asarray(d.coupling).T @ (np.asarray(d.gains) * np.asarray(d.offset)) + np.asarray(d.stiffness * d.rest)
    want = np.linalg.solve(h, (np.asarray(tau) + np.asarray(q)[:, None] * bias).T).T
    np.testing.assert_allclose(np.asarray(weighted(d, tau, q)), want, atol=1e-12)
    check_jvp(_weighted, (_leaves(d), tau, q), seed=3)
    check_jvp(_weighted, (_leaves(jh.handset_dynamics()), jnp.zeros((6, 25)), jnp.zeros(6)), seed=4)


def test_jvp_under_vmap_and_jit_keeps_the_batch_axis(dyn):
    """Regression: a derivative rule whose primal output moved the vmapped axis gave
    transposed tangents under jit (complete_posture with one mask for a batch of inputs)."""
    tau = jnp.asarray(np.random.default_rng(9).normal(size=(3, 25)))

    def f(values):
        return jh.complete_posture(dyn, _MASK, values, tau)

    eager = jax.jvp(f.__call__, (_VALUES,), (_VALUES,))[1]
    jitted = jax.jvp(jax.jit(f), (_VALUES,), (_VALUES,))[1]
    assert jitted.shape == eager.shape == (3, 25)
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-13)
    # vmapped over subjects (each its own Dynamics), as fit_dynamics_batch does
    scales = jnp.asarray([1.0, 1.3])

    def one(scale, k_dot):
        return jax.jvp(lambda k: jh.natural_posture(eqx.tree_at(lambda d: d.stiffness, dyn, k), tau), (scale * dyn.stiffness,), (k_dot,))[1]

    k_dots = jnp.asarray(np.random.default_rng(10).normal(size=(2, 25)))
    out = jax.jit(jax.vmap(one))(scales, k_dots)
    ref = jnp.stack([one(scales[i], k_dots[i]) for i in range(2)])
    np.testing.assert_allclose(np.asarray(out), np.asarray(ref), atol=1e-13)


def test_float32_agrees_with_float64():
    tau = np.random.default_rng(7).normal(size=(16, 25))
    d64, d32 = jh.handset_dynamics(jnp.float64), jh.handset_dynamics(jnp.float32)
    lim64, lim32 = jh.default_limits(jnp.float64), jh.default_limits(jnp.float32)
    a = jh.natural_posture(d32, jnp.asarray(tau, jnp.float32))
    assert a.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(a), np.asarray(jh.natural_posture(d64, jnp.asarray(tau))), atol=1e-5)
    b = jh.natural_posture(d32, jnp.asarray(tau, jnp.float32), limits=lim32)
    np.testing.assert_allclose(np.asarray(b), np.asarray(jh.natural_posture(d64, jnp.asarray(tau), limits=lim64)), atol=1e-5)
    mask, values = jh.known_angles({"M2x": 0.9, "T2x": 0.4}, jnp.float32)
    c = jh.complete_posture(d32, mask, values)
    np.testing.assert_allclose(np.asarray(c), np.asarray(jh.complete_posture(d64, mask, values.astype(jnp.float64))), atol=1e-5)


def test_bad_input():
    dyn = jh.handset_dynamics()
    with pytest.raises(ValueError, match=r"tau_hat: expected shape \(\*batch, 25\), got \(3, 24\)"):
        jh.natural_posture(dyn, jnp.zeros((3, 24)))
    with pytest.raises(Exception, match="tau_hat contains NaN or inf"):
        jax.jit(jh.natural_posture)(dyn, jnp.full(25, jnp.inf))
    bad_k = eqx.tree_at(lambda d: d.stiffness, dyn, dyn.stiffness.at[3].set(0.0))
    with pytest.raises(Exception, match="stiffness must be positive"):
        jax.jit(jh.natural_posture)(bad_k, jnp.zeros(25))
    bad_w = eqx.tree_at(lambda d: d.gains, dyn, dyn.gains.at[0].set(-1.0))
    with pytest.raises(Exception, match="gains must be non-negative"):
        jh.natural_posture(bad_w, jnp.zeros(25))
    with pytest.raises(ValueError, match="unknown DOF name 'M5x'"):
        jh.known_angles({"M5x": 0.1})
    with pytest.raises(ValueError, match="known_mask and known_values must have the same shape"):
        jh.complete_posture(dyn, jnp.zeros(25, bool), jnp.zeros((2, 25)))
    with pytest.raises(ValueError, match="known_mask: expected a boolean array"):
        jh.complete_posture(dyn, jnp.zeros(25), jnp.zeros(25))
    with pytest.raises(Exception, match="known_values contains NaN or inf"):
        jh.complete_posture(dyn, jnp.ones(25, bool), jnp.full(25, jnp.nan))
    with pytest.raises(ValueError, match="JointLimits: lower > upper .* at T1x"):
        jh.JointLimits(jnp.ones(25), jnp.zeros(25).at[1:].set(2.0))
    with pytest.raises(Exception, match="limits: lower > upper"):
        jax.jit(lambda lo: jh.natural_posture(dyn, jnp.zeros(25), limits=jh.JointLimits(lo, jnp.zeros(25))))(jnp.ones(25))
    with pytest.raises(ValueError, match="Dynamics.gains: expected shape"):
        jh.Dynamics(dyn.stiffness, dyn.coupling, dyn.gains[:2], dyn.offset)
    with pytest.raises(ValueError, match="limits: expected a JointLimits"):
        jh.natural_posture(dyn, jnp.zeros(25), limits=(0, 1))
    assert DOF_NAMES[0] == "T1x"


def test_a_hessian_that_is_not_positive_definite_raises_instead_of_nan():
    """K > 0 and W >= 0 make H positive definite in exact arithmetic, not in float32 with gains
    1e8 times the default's: natural_posture, weighted_natural_posture and complete_posture
    gave NaN silently (a NaN no check explained came back as it was)."""
    d32 = jh.default_dynamics(jnp.float32)
    stiff = eqx.tree_at(lambda d: d.gains, d32, d32.gains * 1e8)
    mask, values = jh.known_angles({"M2x": 0.6}, jnp.float32)
    tau = jnp.zeros((2, 25), jnp.float32)
    calls = (lambda d: jh.natural_posture(d, tau), lambda d: jh.natural_posture(d, tau, limits=jh.default_limits(jnp.float32)),
             lambda d: jh.equilibrium.weighted_natural_posture(d, tau, 1.0), lambda d: jh.complete_posture(d, mask, values, tau))
    for call in calls:
        with pytest.raises(Exception, match="the energy's Hessian H = K \\+ AᵀWA is not positive definite"):
            jax.block_until_ready(call(stiff))
        with pytest.raises(Exception, match="the energy's Hessian H = K \\+ AᵀWA is not positive definite"):
            jax.block_until_ready(jax.jit(call)(stiff))
        assert np.all(np.isfinite(np.asarray(call(d32))))


def test_rest_posture_of_the_springs():
    """θ₀ moves the springs' zero: zero reproduces the paper; the natural posture under no input
    is θ₀ itself when θ₀ satisfies every coupling line, and always the energy's minimum."""
    dyn = jh.handset_dynamics()
    np.testing.assert_array_equal(np.asarray(dyn.rest), np.zeros(25))
    rng = np.random.default_rng(3)
    tau = jnp.asarray(rng.normal(size=25))
    rest = jnp.asarray(rng.uniform(0.0, 0.5, size=25))
    curled = eqx.tree_at(lambda d: d.rest, dyn, rest)
    theta = jh.natural_posture(curled, tau)
    grad = jax.grad(jh.dynamics.total_energy, 1)(curled, theta, tau)
    np.testing.assert_allclose(np.asarray(grad), 0.0, atol=1e-10)  # the minimum of the total energy
    # no couplings: each joint sits at its rest angle plus its input over its stiffness
    springs = jh.Dynamics(dyn.stiffness, dyn.coupling[:0], dyn.gains[:0], dyn.offset[:0], rest=rest)
    np.testing.assert_allclose(np.asarray(jh.natural_posture(springs, tau)), np.asarray(rest + tau / dyn.stiffness), atol=1e-12)
    # completion holds the known angles and minimises the same energy over the rest
    mask, values = jh.known_angles({"M2x": 0.9})
    completed = jh.complete_posture(curled, mask, values)
    free = ~np.asarray(mask)
    g = np.asarray(jax.grad(jh.dynamics.total_energy, 1)(curled, completed))
    np.testing.assert_allclose(g[free], 0.0, atol=1e-10)
    with pytest.raises(ValueError, match=r"Dynamics.rest: expected shape \(25,\)"):
        jh.Dynamics(dyn.stiffness, dyn.coupling, dyn.gains, dyn.offset, rest=jnp.zeros(3))
    made = jh.make_dynamics({n: 1.0 for n in DOF_NAMES}, [], rest={"I3x": 0.2})
    assert float(made.rest[jh.dof_index("I3x")]) == 0.2


def test_completion_with_nothing_known_is_the_natural_posture():
    """The pose editor's drive mode runs `complete_posture` with an empty mask as
    `natural_posture` (one compiled program): the two agree, within the limits and without."""
    dyn, limits = jh.default_dynamics(), jh.default_limits()
    tau = np.random.default_rng(3).normal(size=(2, len(DOF_NAMES))) * np.array([[0.05], [1.0]])
    nothing, values = np.zeros(len(DOF_NAMES), bool), np.zeros(len(DOF_NAMES))
    for t in tau:
        for lim in (None, limits):
            want = np.asarray(jh.natural_posture(dyn, t, limits=lim))
            np.testing.assert_allclose(np.asarray(jh.complete_posture(dyn, nothing, values, t, limits=lim)), want, atol=1e-12)


def test_batched_completion_runs_no_lapack_kernel(dyn):
    """`complete_posture` under vmap, with its forward-mode Jacobian, compiles to plain XLA
    operations: jaxlib 0.10's batched LAPACK Cholesky waits on XLA's intra-op thread pool, and
    two such kernels at once never finished on a two-core machine (`fit_track_dynamics` hung)."""
    import re

    from jaxhand.equilibrium import _cholesky, spd_solve

    rng = np.random.default_rng(0)
    mask = jnp.asarray(rng.uniform(size=(50, 25)) < 0.3)
    values = jnp.asarray(rng.uniform(0.0, 0.5, size=(50, 25)))

    def both(k):
        d = eqx.tree_at(lambda d: d.stiffness, dyn, k)
        f = jax.vmap(lambda m, v: jh.complete_posture(d, m, v))
        return f(mask, values)

    program = jax.jit(lambda k: (both(k), jax.jacfwd(both)(k))).lower(dyn.stiffness).compile().as_text()
    assert not re.findall(r'custom_call_target="(lapack_[^"]+)"', program)
    # and the factor and solves are LAPACK's to rounding
    a = rng.normal(size=(4, 25, 25))
    h = a @ np.swapaxes(a, 1, 2) + 25 * np.eye(25)
    np.testing.assert_allclose(_cholesky(jnp.asarray(h)), np.linalg.cholesky(h), atol=1e-12)
    b = rng.normal(size=(4, 25, 3))
    np.testing.assert_allclose(jax.vmap(spd_solve)(jnp.asarray(h), jnp.asarray(b)), np.linalg.solve(h, b), atol=1e-12)
    assert np.all(np.isnan(np.asarray(spd_solve(jnp.asarray(-h[0]), jnp.asarray(b[0])))))  # not positive definite
