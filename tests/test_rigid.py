"""The rigid-transform helpers of the root estimate: the rotation exponential, weighted Kabsch and
the geodesic angle, with their derivatives (float64, against finite differences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gradcheck import check_jvp
from jaxhand.fitting.rigid import kabsch, rotation_angle, so3_exp


def _rotations(n, seed):
    return jnp.asarray(Rotation.random(n, random_state=seed).as_matrix())


def test_so3_exp_is_rodrigues_and_smooth_at_zero():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(6, 3))
    np.testing.assert_allclose(so3_exp(jnp.asarray(w)), Rotation.from_rotvec(w).as_matrix(), atol=1e-13)
    for w0 in (np.zeros(3), np.array([3e-4, -2e-4, 1e-4]), w[0]):
        check_jvp(so3_exp, jnp.asarray(w0), seed=1)


def test_rotation_angle_is_the_geodesic_distance():
    a, b = _rotations(50, 2), _rotations(50, 3)
    want = np.linalg.norm((Rotation.from_matrix(np.asarray(a)) * Rotation.from_matrix(np.asarray(b)).inv()).as_rotvec(), axis=-1)
    np.testing.assert_allclose(rotation_angle(a, b), want, atol=1e-12)
    tiny = so3_exp(jnp.asarray([1e-9, 0.0, 0.0]))
    np.testing.assert_allclose(rotation_angle(tiny, jnp.eye(3)), 1e-9, rtol=1e-6)  # accurate near 0


def _angle_to(r0):
    return lambda w: rotation_angle(so3_exp(w) @ r0, r0)


@pytest.mark.parametrize("where", ["random", "equal", "pi apart"])
def test_rotation_angle_has_a_finite_derivative_everywhere(where):
    """At equal rotations (√0) and at rotations π apart (arcsin's slope at 1) the derivative was
    NaN; there the distance has none, and 0 is a subgradient."""
    r0 = _rotations(1, 4)[0]
    w = {"random": jnp.asarray([0.3, -0.5, 0.8]), "equal": jnp.zeros(3), "pi apart": jnp.asarray([np.pi, 0.0, 0.0])}[where]
    grad = jax.grad(_angle_to(r0))(w)
    assert np.all(np.isfinite(np.asarray(grad)))
    if where == "random":
        check_jvp(_angle_to(r0), w, seed=5)
        np.testing.assert_allclose(np.linalg.norm(grad), 1.0, rtol=1e-9)  # a distance: unit slope along the geodesic
    else:
        np.testing.assert_array_equal(grad, 0.0)


def test_kabsch_recovers_a_similarity_and_ignores_weightless_points():
    rng = np.random.default_rng(6)
    src = jnp.asarray(rng.normal(size=(2, 12, 3)))
    rot, t, s = _rotations(2, 7), jnp.asarray(rng.normal(size=(2, 3))), jnp.asarray([0.8, 1.3])
    dst = s[:, None, None] * jnp.einsum("bij,bnj->bni", rot, src) + t[:, None]
    weights = jnp.ones((2, 12)).at[:, :3].set(0.0)
    dst = dst.at[:, :3].add(5.0)  # moved points that carry no weight
    r_fit, t_fit, s_fit = kabsch(src, dst, weights, with_scale=True)
    np.testing.assert_allclose(r_fit, rot, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)
    np.testing.assert_allclose(s_fit, s, atol=1e-12)
    mirrored = src * jnp.asarray([-1.0, 1.0, 1.0])  # a reflection is not a rotation
    r_ref, _, _ = kabsch(src, mirrored, jnp.ones((2, 12)))
    np.testing.assert_allclose(jnp.linalg.det(r_ref), 1.0, atol=1e-12)
