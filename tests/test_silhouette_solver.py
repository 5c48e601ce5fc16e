"""The one-pass silhouette Jacobian (`jaxhand.silhouette.silhouette_jacobian`) and the pieces of
`jaxhand.fitting.silhouette_solver` (the custom JVP of the fit's silhouette residual, the coarse
stage mesh): against JAX's forward mode through `soft_silhouette`, float64, a small mesh."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from jaxhand.camera import look_at
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.fitting.silhouette_solver import coarse_surface, silhouette_residual
from jaxhand.silhouette import silhouette_jacobian, silhouette_pairs_needed, soft_silhouette
from jaxhand.surface import Surface


@pytest.fixture(scope="module")
def scene():
    ico = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    v = jnp.asarray(np.asarray(ico.vertices) * np.array([1.0, 0.7, 1.2]))
    f = jnp.asarray(np.asarray(ico.faces), jnp.int32)
    cams = [look_at((0.25 * np.cos(a), 0.25 * np.sin(a), 0.08), (0.0, 0.0, 0.0), width=24, height=20, fov_y=0.6) for a in (0.3, 1.6)]
    basis = jnp.asarray(np.random.default_rng(0).normal(size=(v.shape[0], 3, 2)) * 0.004)

    def vertices_of(y, model):
        base, b = model
        return base + y[:3] + b @ y[3:]  # a translation and two random deformations: P = 5

    return v, f, cams, (v, basis), vertices_of


def _reference(scene, y, sigma, max_pairs):
    _, f, cams, model, vertices_of = scene
    fun = lambda y_: soft_silhouette(vertices_of(y_, model), f, cams, sigma=sigma, max_pairs=max_pairs)  # noqa: E731
    return cacheable_jit(lambda y_: (fun(y_), jax.jacfwd(fun)(y_)))(y)  # one stored program


def test_jacobian_matches_forward_mode(scene):
    """Exact where every pair is kept (rtol tiny); the default truncation is tested through
    `silhouette_residual` below."""
    rtol, tol = 1e-9, 1e-7
    _, f, cams, model, vertices_of = scene
    y = jnp.asarray([0.002, -0.003, 0.001, 0.3, -0.2])
    sigma = 0.7
    pairs = 2 * silhouette_pairs_needed(vertices_of(y, model), f, cams, sigma=sigma)
    image, jac = silhouette_jacobian(
        vertices_of(y, model), jax.jacfwd(vertices_of)(y, model), f, cams, sigma=sigma, max_pairs=pairs, rtol=rtol, max_active=pairs
    )
    ref, ref_jac = _reference(scene, y, sigma, pairs)
    assert image.shape == ref.shape and jac.shape == ref_jac.shape == ref.shape + (5,)
    np.testing.assert_allclose(image, ref, atol=1e-12)
    assert float(jnp.linalg.norm(jac - ref_jac) / jnp.linalg.norm(ref_jac)) < tol


def test_residual_jvp_and_vjp(scene):
    _, f, cams, model, vertices_of = scene
    y = jnp.asarray([0.001, 0.002, -0.001, -0.1, 0.2])
    sigma = 0.7
    pairs = 2 * silhouette_pairs_needed(vertices_of(y, model), f, cams, sigma=sigma)
    fun = lambda y_: silhouette_residual(y_, model, vertices_of, f, cams, (20, 24), sigma, pairs)  # noqa: E731
    ref, ref_jac = _reference(scene, y, sigma, pairs)
    np.testing.assert_allclose(fun(y), ref, atol=1e-6)  # images in float32
    jac = cacheable_jit(jax.jacfwd(fun))(y)
    assert float(jnp.linalg.norm(jac - ref_jac) / jnp.linalg.norm(ref_jac)) < 2e-2
    w = jnp.asarray(np.random.default_rng(1).normal(size=ref.shape))
    grad = cacheable_jit(jax.grad(lambda y_: jnp.sum(w * fun(y_))))(y)  # reverse mode: the JVP transposed
    np.testing.assert_allclose(grad, jnp.einsum("chw,chwp->p", w, jac), rtol=1e-4, atol=1e-6)


def test_jacobian_bad_input(scene):
    v, f, cams, model, vertices_of = scene
    jac = jax.jacfwd(vertices_of)(jnp.zeros(5), model)
    with pytest.raises(ValueError, match="vertex_jacobian must have shape"):
        silhouette_jacobian(v, jac[:-1], f, cams)
    with pytest.raises(ValueError, match="sigma must be positive"):
        silhouette_jacobian(v, jac, f, cams, sigma=jnp.asarray(-0.5))
    with pytest.raises(ValueError, match="rtol must be a float"):
        silhouette_jacobian(v, jac, f, cams, rtol=2.0)
    with pytest.raises(ValueError, match="one mesh"):
        silhouette_jacobian(jnp.stack([v, v]), jac, f, cams)
    need = silhouette_pairs_needed(v, f, cams, sigma=0.7)
    with pytest.raises(Exception, match="max_pairs"):
        jax.block_until_ready(silhouette_jacobian(v, jac, f, cams, sigma=0.7, max_pairs=need - 1))


def test_coarse_surface(scene):
    v, f, *_ = scene
    w = jnp.asarray(np.random.default_rng(2).dirichlet(np.ones(20), size=v.shape[0]))
    surface = Surface(v, f, w)
    coarse = coarse_surface(surface, 0.012)
    assert coarse.faces.shape[0] < f.shape[0] and coarse.vertices.shape[0] < v.shape[0]
    np.testing.assert_allclose(np.sum(np.asarray(coarse.weights), axis=1), 1.0, atol=1e-12)
    assert int(jnp.max(coarse.faces)) < coarse.vertices.shape[0]
    same = coarse_surface(surface, 1e-6)  # a cell smaller than any edge: the surface unchanged
    assert same.faces.shape == f.shape
    with pytest.raises(ValueError, match="cell"):
        coarse_surface(surface, 0.0)
