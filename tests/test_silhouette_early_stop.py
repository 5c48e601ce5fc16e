"""What makes the silhouette stages cheaper: `StageLevenbergMarquardt` (a stage ends when its
accepted steps stop lowering the loss) and `silhouette_jacobian`'s loop over the kept pairs in
chunks (a traced bound). Small problems, float64; the fit itself is a slow test."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import trimesh

import jaxhand.program_store as program_store
import jaxhand.silhouette as silhouette
from jaxhand.camera import look_at
from jaxhand.fitting.silhouette_solver import StageLevenbergMarquardt
from jaxhand.silhouette import silhouette_jacobian, silhouette_pairs_needed

_T = jnp.linspace(0.0, 1.0, 12)
_DATA = 2.0 * jnp.exp(-1.3 * _T) + 0.05 * jnp.sin(17.0 * _T)  # no exact fit: the loss settles above 0


def _residual(y, args):
    return y[0] * jnp.exp(y[1] * _T) - _DATA


def _solve(ftol, max_steps, final=False):
    solver = StageLevenbergMarquardt(1e-30, 1e-30, ftol=ftol, final_ftol=0.0)  # optimistix's own test never met
    solver = solver.final_stage() if final else solver
    sol = optx.least_squares(_residual, solver, jnp.asarray([1.0, 0.0]), max_steps=max_steps, throw=False)
    return sol, float(0.5 * jnp.sum(_residual(sol.value, None) ** 2))


def test_stage_stops_when_settled():
    stopped, loss = _solve(1e-3, 40)
    steps = int(stopped.stats["num_steps"])
    assert stopped.result == optx.RESULTS.successful and 1 < steps < 40
    before, loss_before = _solve(1e-3, steps - 1)  # one step earlier: not yet settled
    assert before.result != optx.RESULTS.successful
    assert 0 <= loss_before - loss <= 1e-3 * loss_before  # the step that ended it gained < ftol
    # ftol = 0 (and the last stage, final_ftol = 0) runs on, and never claims success
    for sol, _ in (_solve(0.0, steps + 2), _solve(1e-3, steps + 2, final=True)):
        assert sol.result != optx.RESULTS.successful and int(sol.stats["num_steps"]) == steps + 2


def test_stage_solver_bad_input():
    with pytest.raises(ValueError, match="ftol"):
        StageLevenbergMarquardt(1e-5, 1e-5, ftol=-1.0)
    with pytest.raises(ValueError, match="final_ftol"):
        StageLevenbergMarquardt(1e-5, 1e-5, final_ftol=float("nan"))


def test_jacobian_chunks_match(monkeypatch):
    """Chunks of 7 kept pairs (a capacity that is no multiple of 7, many iterations) give the
    Jacobian of one chunk holding them all."""
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.04)
    v = jnp.asarray(np.asarray(ico.vertices))
    f = jnp.asarray(np.asarray(ico.faces), jnp.int32)
    cams = [look_at((0.25, 0.05, 0.08), (0.0, 0.0, 0.0), width=16, height=14, fov_y=0.6)]
    jac = jnp.asarray(np.random.default_rng(3).normal(size=(v.shape[0], 3, 2)) * 0.004)
    pairs = silhouette_pairs_needed(v, f, cams, sigma=0.7) + 5
    run = lambda capacity: silhouette_jacobian(v, jac, f, cams, sigma=0.7, max_pairs=pairs, rtol=1e-6, max_active=capacity)  # noqa: E731
    one_chunk = run(pairs)  # capacity <= the default chunk: a single iteration
    monkeypatch.setattr(silhouette, "_JACOBIAN_CHUNK", 7)
    before = program_store.store_programs(False)  # traced here, with the patched chunk
    try:
        chunked = run(pairs - 1)  # a new static capacity: traced again with chunks of 7
    finally:
        program_store.store_programs(before)
    assert pairs > 7 * 4
    np.testing.assert_allclose(chunked[0], one_chunk[0], atol=1e-14)
    np.testing.assert_allclose(chunked[1], one_chunk[1], rtol=1e-9, atol=1e-12)
    assert float(jnp.max(jnp.abs(one_chunk[1]))) > 0


@pytest.mark.slow
def test_fit_reports_stage_steps_honestly():
    """A stage that ran out of steps is never reported converged."""
    import jaxhand as jh
    from jaxhand import fitting

    hand = jh.default_hand()
    rest = hand.posed_vertices(jnp.zeros(25))
    cams = jh.default_views(rest, n=2, width=32, height=32)
    theta = jnp.zeros(25).at[6].set(0.6)
    masks = jh.soft_silhouette(hand.posed_vertices(theta), hand.faces, cams, sigma=1e-3) >= 0.5
    obs = fitting.Observations(silhouettes=fitting.SilhouetteObs(masks, cams))
    fit = fitting.fit_pose(hand, obs, parametrisation="inputs", schedule=[(16, 1.0), (32, 0.5)], max_steps=6)
    assert len(fit.stage_steps) == 2 and all(1 <= s <= 6 for s in fit.stage_steps)
    if fit.stage_steps[-1] == 6:  # the last stage runs to max_steps (FINAL_STAGE_FTOL = 0)
        assert not bool(fit.converged) and any("max_steps" in m or "steps" in m for m in fit.issues)
    assert int(fit.n_steps) == sum(fit.stage_steps)
