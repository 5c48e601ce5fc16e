"""fit_dynamics_silhouettes' identifiability report: a spring the motions never move (the thumb's, under index inputs) is
reported undetermined and the fit is never `converged` over it."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxhand.camera import default_views
from jaxhand.dynamics import handset_dynamics
from jaxhand.equilibrium import direct_inputs, natural_posture
from jaxhand.fitting.silhouette_dynamics import SilhouetteMotions, fit_dynamics_silhouettes
from jaxhand.hand import default_hand


@pytest.mark.slow
def test_a_spring_no_motion_moves_is_undetermined_and_never_converged():
    """(slow: ~45 s of CPU, the compile of the silhouette fit and its Jacobian)"""
    rr = pytest.importorskip("jaxhand.render.rasterizer")
    hand = default_hand()
    truth = handset_dynamics()  # couplings within each finger: no coupling reaches the thumb: an index input never moves it
    size = 24
    cams = default_views(hand.posed_vertices(jnp.zeros(25)), n=2, width=size, height=size)
    tau = jnp.stack([direct_inputs({"I2x": 1.0}), direct_inputs({"I2x": 0.5})])
    theta = natural_posture(truth, tau)
    assert float(jnp.max(jnp.abs(theta[:, :5]))) == 0.0  # the thumb stays at rest
    with rr.Renderer(size, size) as r:
        masks = r.silhouette(np.asarray(hand.posed_vertices(theta)), np.asarray(hand.faces), cams)
    data = SilhouetteMotions(masks, cams, tau_hat=tau)
    fit = fit_dynamics_silhouettes(truth, hand, data, stiffness=["I2x", "T2x"], max_steps=3, rounds=1)
    rep = fit.report
    assert rep.names == ("K[I2x]", "K[T2x]")
    assert not bool(rep.identifiable) and int(rep.rank) == 1
    np.testing.assert_array_equal(np.asarray(rep.undetermined), [False, True])
    assert np.isinf(float(rep.std_error[1])) and np.isfinite(float(rep.std_error[0]))
    assert not bool(fit.converged) and fit.status == "not identifiable"
    assert "NOT IDENTIFIABLE" in rep.summary() and "scaled px" in rep.summary()
    with pytest.raises(ValueError, match="threshold: expected a finite number > 0"):
        fit_dynamics_silhouettes(truth, hand, data, stiffness=["I2x"], threshold=0.0)
