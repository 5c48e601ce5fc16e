"""Property tests of the public numerical API (hypothesis).

Default run (small and fast): batching (a batch gives each item's answer) and float32/float64
agreement for forward_kinematics, natural_posture, complete_posture, skin and Hand.pose.

Slow set (issue 13, acceptance): a fuzz of forward_kinematics, natural_posture,
complete_posture, skin, Hand.pose, soft_silhouette and project over shapes, dtypes, NaN, inf
and extreme values. Every call must either return finite values or raise an explained error
(a `ValueError` while tracing, or one of the package's run-time messages): zero unexplained
exceptions and no silent NaN. The one documented exception is `project`, a pure coordinate
map that propagates a NaN point to its own pixel (and nowhere else).

Value domain: every float the dtype holds, NaN and inf included, for the angles of
forward_kinematics and Hand.pose; magnitudes up to 1e30 (plus NaN and inf) for the inputs of
natural_posture and complete_posture, for root translations and skinning transforms (beyond
that, sums of finite float32 inputs can overflow to inf: the solvers check their inputs, not
their results, to stay at the speed of one pass over the batch), and up to 1e6 m for the
vertices of the silhouette and the points of the projection.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from jaxhand import (
    Hand,
    complete_posture,
    default_dynamics,
    default_limits,
    default_skeleton,
    forward_kinematics,
    natural_posture,
    project,
    skin,
    soft_silhouette,
)
from jaxhand.camera import look_at
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.kinematics import skinning_transforms
from jaxhand.surface import Surface

EXPLAINED = re.compile(
    r"contains NaN or inf|expected shape|must have shape|expected rigid 4x4|lower > upper|must be positive|"
    r"must be non-negative|expected a boolean|must have the same shape"
)
BATCHES = [(), (1,), (3,), (2, 2)]
DTYPES = [np.float32, np.float64]


def _skeleton(dtype):
    s = default_skeleton()
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), s)


def _tiny_hand(dtype):
    v = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.01, 0.01, 0.01], [0.02, 0.0, 0.01]])
    f = np.array([[0, 1, 2], [1, 3, 2], [1, 4, 3]])
    w = np.zeros((5, 20))
    w[:3, 0] = 1.0
    w[3:, 6] = 1.0
    return Hand(_skeleton(dtype), default_dynamics(dtype), default_limits(dtype), Surface(jnp.asarray(v, dtype), f, jnp.asarray(w, dtype)))


def _rigid(rng, batch, max_t=1.0):
    from scipy.spatial.transform import Rotation

    n = int(np.prod(batch)) if batch else 1
    m = np.tile(np.eye(4), (n, 1, 1))
    m[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    m[:, :3, 3] = rng.uniform(-max_t, max_t, size=(n, 3))
    return m.reshape(batch + (4, 4))


# ------------------------------------------------------------------ default run: properties


@pytest.fixture(scope="module")
def fns():
    """One compiled function per API entry, reused by every example."""
    return {
        "fk": cacheable_jit(lambda s, t, r: forward_kinematics(s, t, r).keypoints),
        "natural": cacheable_jit(lambda d, t, lim: natural_posture(d, t, limits=lim)),
        "complete": cacheable_jit(lambda d, m, v: complete_posture(d, m, v)),
        "pose": cacheable_jit(lambda h, t: h.pose(t)),
    }


# Angles subnormal in float32 or float64 are left out: XLA's CPU kernels flush them to zero.
angles = hnp.arrays(np.float64, (3, 25), elements=st.floats(-1.5, 1.5, width=32, allow_subnormal=False))


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(theta=angles, seed=st.integers(0, 2**31 - 1))
def test_batching_and_float32_agree(fns, theta, seed):
    rng = np.random.default_rng(seed)
    root = _rigid(rng, (3,), 0.2)
    mask = jnp.asarray(rng.random((3, 25)) < 0.3)
    out = {}
    for dtype in DTYPES:
        skel, dyn = _skeleton(dtype), default_dynamics(dtype)
        t = jnp.asarray(theta, dtype)
        kp = fns["fk"](skel, t, jnp.asarray(root, dtype))
        for i in range(3):  # a batch gives each item's answer
            np.testing.assert_allclose(np.asarray(kp[i]), np.asarray(fns["fk"](skel, t[i], jnp.asarray(root[i], dtype))), atol=1e-6)
        tau = t * 0.3
        nat = fns["natural"](dyn, tau, default_limits(dtype))
        np.testing.assert_allclose(np.asarray(nat[1]), np.asarray(fns["natural"](dyn, tau[1], default_limits(dtype))), atol=1e-6)
        comp = fns["complete"](dyn, mask, t)
        np.testing.assert_allclose(np.asarray(comp[2]), np.asarray(fns["complete"](dyn, mask[2], t[2])), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(comp)[np.asarray(mask)], np.asarray(t)[np.asarray(mask)])
        v, n = fns["pose"](_tiny_hand(dtype), t)
        out[dtype] = (kp, nat, comp, v, n)
        for x in out[dtype]:
            assert x.dtype == dtype
    for a, b, tol in zip(out[np.float32], out[np.float64], (2e-6, 1e-5, 1e-5, 2e-6, 1e-4)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b), atol=tol)


def test_skin_batches_like_its_items():
    hand = _tiny_hand(np.float64)
    theta = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (2, 3, 25)))
    t = skinning_transforms(hand.skeleton, theta)
    v = skin(hand.surface, t)
    assert v.shape == (2, 3, 5, 3)
    np.testing.assert_allclose(np.asarray(v[1, 2]), np.asarray(skin(hand.surface, t[1, 2])), atol=1e-14)
    np.testing.assert_allclose(np.asarray(skin(_tiny_hand(np.float32).surface, t.astype(jnp.float32))), np.asarray(v), atol=1e-6)


# ------------------------------------------------------------------ slow set: fuzz


def _values(dtype, allow_special=True, max_abs=None):
    width = 32 if dtype == np.float32 else 64
    if max_abs is None:
        special = st.floats(width=width, allow_nan=allow_special, allow_infinity=allow_special)
    else:
        m = float(np.asarray(max_abs, dtype))  # a bound the dtype holds exactly
        special = st.floats(-m, m, width=width) | (st.sampled_from([np.nan, np.inf, -np.inf]) if allow_special else st.nothing())
    return st.one_of(st.floats(-3.0, 3.0, width=width), special)


@st.composite
def _array(draw, trailing, dtype=None, max_abs=None, batch=None):
    dtype = dtype or draw(st.sampled_from(DTYPES))
    batch = draw(st.sampled_from(BATCHES)) if batch is None else batch
    return draw(hnp.arrays(dtype, batch + trailing, elements=_values(dtype, max_abs=max_abs)))


def _finite(*xs) -> bool:
    return all(np.all(np.isfinite(np.asarray(x))) for x in xs if x is not None)


def _outcome(fn, *inputs_finite):
    """Run `fn`; 'error' for an explained error, else its outputs (asserted finite when every
    input is finite). Unexplained exceptions propagate and fail the test."""
    try:
        out = fn()
        out = jax.block_until_ready(out)
    except ValueError as err:
        assert EXPLAINED.search(str(err)), f"unexplained ValueError: {err}"
        return "error"
    except Exception as err:  # an eqx.error_if at run time
        assert EXPLAINED.search(str(err)), f"unexplained {type(err).__name__}: {str(err)[:500]}"
        return "error"
    leaves = jax.tree_util.tree_leaves(out)
    assert _finite(*leaves), "a silent NaN or inf output"
    return "ok"


SLOW = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_fuzz_forward_kinematics_and_pose(data):
    dtype = data.draw(st.sampled_from(DTYPES))
    batch = data.draw(st.sampled_from(BATCHES))
    theta = data.draw(_array((25,), dtype, batch=batch))
    kind = data.draw(st.sampled_from(["none", "rigid", "far", "nan", "scaled"]))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31 - 1)))
    root = None if kind == "none" else _rigid(rng, batch, 1e30 if kind == "far" else 1.0).astype(dtype)
    if kind == "nan":
        root.reshape(-1)[int(rng.integers(0, root.size))] = rng.choice([np.nan, np.inf])
    if kind == "scaled":
        root[..., :3, :3] *= 1.5
    bad_input = not _finite(theta, root) or kind == "scaled"
    for fn in (lambda: forward_kinematics(_skeleton(dtype), theta, root), lambda: _tiny_hand(dtype).pose(theta, root)):
        got = _outcome(fn)
        assert (got == "error") == bad_input, (kind, got)


@pytest.mark.slow
@SLOW
@given(tau=_array((25,), max_abs=1e30), with_limits=st.booleans())
def test_fuzz_natural_posture(tau, with_limits):
    dyn = default_dynamics(tau.dtype)
    got = _outcome(lambda: natural_posture(dyn, tau, limits=default_limits(tau.dtype) if with_limits else None))
    if not _finite(tau):
        assert got == "error"


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_fuzz_complete_posture(data):
    dtype = data.draw(st.sampled_from(DTYPES))
    batch = data.draw(st.sampled_from(BATCHES))
    values = data.draw(_array((25,), dtype, max_abs=1e30, batch=batch))
    mask = data.draw(hnp.arrays(np.bool_, batch + (25,)))
    tau = data.draw(st.none() | _array((25,), dtype, max_abs=1e30, batch=batch))
    got = _outcome(lambda: complete_posture(default_dynamics(dtype), mask, values, tau))
    known_bad = not _finite(np.where(mask, values, 0.0), tau)
    assert (got == "error") == known_bad  # NaN where the mask is False is allowed


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_fuzz_skin(data):
    dtype = data.draw(st.sampled_from(DTYPES))
    batch = data.draw(st.sampled_from(BATCHES))
    hand = _tiny_hand(dtype)
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31 - 1)))
    t = np.asarray(skinning_transforms(hand.skeleton, jnp.asarray(rng.uniform(-2, 2, batch + (25,)), dtype)))
    noise = data.draw(hnp.arrays(dtype, t.shape, elements=_values(dtype, max_abs=1e30)))
    if data.draw(st.booleans()):
        t = t + noise
    got = _outcome(lambda: skin(hand.surface, t))
    assert (got == "error") == (not _finite(t))


@pytest.mark.slow
@SLOW
@given(data=st.data())
def test_fuzz_soft_silhouette_and_project(data):
    cam = look_at(jnp.array([0.0, 0.0, 0.5]), jnp.zeros(3), up=jnp.array([0.0, 1.0, 0.0]), width=8, height=8, focal=20.0)
    dtype = data.draw(st.sampled_from(DTYPES))
    batch = data.draw(st.sampled_from([(), (2,)]))
    v = data.draw(hnp.arrays(dtype, batch + (4, 3), elements=_values(dtype, max_abs=1e6)))
    faces = jnp.array([[0, 1, 2], [1, 2, 3]])
    got = _outcome(lambda: soft_silhouette(v, faces, cam))
    assert (got == "error") == (not _finite(v))
    uv, depth = project(cam, v)
    uv, depth = np.asarray(uv), np.asarray(depth)
    bad_point = ~np.all(np.isfinite(v), axis=-1)
    # NaN only where the point itself is not finite
    assert np.all(np.isfinite(uv[~bad_point])) and np.all(np.isfinite(depth[~bad_point]))
