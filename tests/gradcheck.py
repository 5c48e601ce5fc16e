"""Derivative checks for the tests: forward mode against central differences along random
directions and reverse mode against forward mode (optimistix's style: a few directions, not a
full Jacobian), compiled as `cacheable_jit` programs that the persistent compilation cache
keeps between runs."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.compilation_cache import cacheable_jit

_COMPILED: dict = {}


def check_jvp(f, args, seed, n_dirs=2, eps=1e-6, rtol=1e-6, atol=1e-8):
    """Forward mode against central differences along random directions, and reverse mode
    against forward mode (``<u, J v> == <Jᵀu, v>``), in float64. `f` should be a module-level
    function: its two compiled helpers are reused by every call with the same shapes (and, through
    cacheable_jit, stored by the persistent compilation cache)."""
    if f not in _COMPILED:
        fd = cacheable_jit(lambda x, v: (jax.vmap(lambda s: f(jax.tree.map(lambda a, d: a + s * d, x, v)))(jnp.asarray([eps, -eps]))))

        def derivs(x, v, u):
            y, dy = jax.jvp(f, (x,), (v,))
            return dy, jax.vjp(f, x)[1](u)[0]

        _COMPILED[f] = fd, cacheable_jit(derivs)
    fd, derivs = _COMPILED[f]
    rng = np.random.default_rng(seed)
    flat, tree = jax.tree.flatten(args)
    out_shape = jax.eval_shape(f, args).shape
    for _ in range(n_dirs):
        v = jax.tree.unflatten(tree, [jnp.asarray(rng.normal(size=np.shape(x))) for x in flat])
        u = jnp.asarray(rng.normal(size=out_shape))
        dy, back = derivs(args, v, u)
        plus, minus = fd(args, v)
        want = (plus - minus) / (2 * eps)
        assert np.all(np.isfinite(np.asarray(dy)))
        np.testing.assert_allclose(np.asarray(dy), np.asarray(want), rtol=rtol, atol=atol * max(1.0, float(jnp.max(jnp.abs(want)))))
        lhs = float(jnp.sum(u * dy))
        rhs = sum(float(jnp.sum(b_ * v_)) for b_, v_ in zip(jax.tree.leaves(back), jax.tree.leaves(v)))
        np.testing.assert_allclose(lhs, rhs, rtol=1e-9, atol=1e-12)
