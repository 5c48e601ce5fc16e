"""Surface, vertex normals and linear-blend skinning (issue 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxhand.skinning import skin
from jaxhand.surface import Surface, vertex_normals

# The 20-frame tree of the core contract: wrist; thumb T1-T3; I, M, R, L with four joints each.
PARENTS = (-1, 0, 1, 2, 0, 4, 5, 6, 0, 8, 9, 10, 0, 12, 13, 14, 0, 16, 17, 18)


def _random_surface(rng, n=60, nnz=3):
    v = rng.normal(size=(n, 3)) * 0.05
    w = np.zeros((n, 20))
    for i in range(n):
        js = rng.choice(20, size=nnz, replace=False)
        w[i, js] = rng.random(nnz) + 0.1
    w /= w.sum(axis=1, keepdims=True)
    f = np.stack([rng.choice(n, size=3, replace=False) for _ in range(2 * n)]).astype(np.int32)
    return Surface(v, f, w)


def _random_rigid(rng, shape=()):
    from scipy.spatial.transform import Rotation

    n = int(np.prod(shape)) if shape else 1
    t = np.tile(np.eye(4), (n, 1, 1))
    t[:, :3, :3] = Rotation.random(n, random_state=rng.integers(1 << 31)).as_matrix()
    t[:, :3, 3] = rng.normal(size=(n, 3)) * 0.1
    return t.reshape(shape + (4, 4))


def _numpy_skin(surface, transforms):
    v = np.asarray(surface.vertices)
    w = np.asarray(surface.weights)
    t = np.asarray(transforms)
    moved = np.einsum("...jab,vb->...jva", t[..., :3, :3], v) + t[..., :, None, :3, 3]
    return np.einsum("vj,...jva->...va", w, moved)


def test_identity_returns_rest_exactly():
    s = _random_surface(np.random.default_rng(0))
    out = skin(s, jnp.tile(jnp.eye(4), (20, 1, 1)))
    np.testing.assert_array_equal(np.asarray(out), np.asarray(s.vertices))
    out = jax.jit(skin)(s, jnp.tile(jnp.eye(4), (2, 3, 20, 1, 1)))
    assert out.shape == (2, 3, s.num_vertices, 3)
    np.testing.assert_array_equal(np.asarray(out[1, 2]), np.asarray(s.vertices))


def test_rigid_motion_of_whole_hand_is_rigid():
    rng = np.random.default_rng(1)
    s = _random_surface(rng)
    g = _random_rigid(rng)
    out = skin(s, jnp.tile(jnp.asarray(g), (20, 1, 1)))
    expect = np.asarray(s.vertices) @ g[:3, :3].T + g[:3, 3]
    np.testing.assert_allclose(np.asarray(out), expect, atol=1e-12)


def test_matches_numpy_reference_batched():
    rng = np.random.default_rng(2)
    s = _random_surface(rng)
    t = _random_rigid(rng, (4, 20))
    np.testing.assert_allclose(np.asarray(skin(s, t)), _numpy_skin(s, t), atol=1e-12)
    # vmap at the boundary agrees with leading batch axes
    np.testing.assert_allclose(np.asarray(jax.vmap(skin, in_axes=(None, 0))(s, t)), np.asarray(skin(s, t)), atol=1e-14)


def test_float32():
    rng = np.random.default_rng(3)
    s = _random_surface(rng)
    s32 = Surface(np.asarray(s.vertices, np.float32), s.faces, np.asarray(s.weights, np.float32))
    t = _random_rigid(rng, (3, 20)).astype(np.float32)
    out = skin(s32, t)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(out), _numpy_skin(s, t.astype(np.float64)), atol=1e-6)


def test_against_smplx_lbs():
    torch = pytest.importorskip("torch")
    lbs_mod = pytest.importorskip("smplx.lbs")
    rng = np.random.default_rng(4)
    s = _random_surface(rng, n=80)
    b, n, j = 3, s.num_vertices, 20
    from scipy.spatial.transform import Rotation

    rot = Rotation.random(b * j, random_state=5).as_matrix().reshape(b, j, 3, 3)
    # smplx regresses joints from vertices: put joint k on vertex k.
    regressor = np.eye(j, n)
    f64 = dict(dtype=torch.float64)
    verts, _ = lbs_mod.lbs(
        betas=torch.zeros(b, 1, **f64),
        pose=torch.tensor(rot, **f64),
        v_template=torch.tensor(np.asarray(s.vertices), **f64),
        shapedirs=torch.zeros(n, 3, 1, **f64),
        posedirs=torch.zeros((j - 1) * 9, n * 3, **f64),
        J_regressor=torch.tensor(regressor, **f64),
        parents=torch.tensor(PARENTS),
        lbs_weights=torch.tensor(np.asarray(s.weights), **f64),
        pose2rot=False,
    )
    joints = torch.tensor(np.asarray(s.vertices)[:j][None].repeat(b, 0), **f64)
    _, transforms = lbs_mod.batch_rigid_transform(torch.tensor(rot, **f64), joints, torch.tensor(PARENTS), dtype=torch.float64)
    ours = skin(s, jnp.asarray(transforms.numpy()))
    np.testing.assert_allclose(np.asarray(ours), verts.numpy(), atol=1e-5)
    np.testing.assert_allclose(np.asarray(ours), verts.numpy(), atol=1e-12)


def test_gradients_wrt_transforms_and_surface():
    rng = np.random.default_rng(6)
    s = _random_surface(rng, n=12)
    t = jnp.asarray(_random_rigid(rng, (2, 20)))
    check_grads(lambda t: skin(s, t), (t,), order=1, modes=("fwd", "rev"), eps=1e-6)
    check_grads(lambda v, w: skin(Surface(v, s.faces, w), t), (s.vertices, s.weights), order=1, modes=("rev",), eps=1e-6)


def test_skin_bad_shape():
    s = _random_surface(np.random.default_rng(7), n=10)
    with pytest.raises(ValueError, match=r"transforms must have shape \(\*batch, 20, 4, 4\)"):
        skin(s, jnp.zeros((19, 4, 4)))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(vertices=np.zeros((4, 2))), r"vertices must have shape \(V, 3\)"),
        (dict(faces=np.zeros((3, 4), int)), r"faces must have shape \(F, 3\)"),
        (dict(faces=np.array([[0, 1, 4]])), r"faces index vertices out of range \[0, 4\)"),
        (dict(faces=np.array([[0, -1, 2]])), r"out of range"),
        (dict(weights=np.ones((4, 19)) / 19), r"weights must have shape \(V, 20\) = \(4, 20\)"),
        (dict(weights=np.ones((4, 20))), r"weights rows must sum to 1"),
        (dict(weights=np.eye(4, 20) * 2 - np.eye(4, 20, 1)), r"weights must be non-negative"),
    ],
)
def test_surface_validation(kwargs, match):
    args = dict(vertices=np.zeros((4, 3)), faces=np.array([[0, 1, 2], [0, 2, 3]]), weights=np.eye(4, 20))
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        Surface(**args)


def test_surface_is_a_pytree_under_jit():
    s = _random_surface(np.random.default_rng(8), n=10)
    assert s.faces.dtype == jnp.int32
    out = jax.jit(lambda s: s.vertices * 2)(s)
    np.testing.assert_allclose(np.asarray(out), 2 * np.asarray(s.vertices))


def _numpy_normals(v, f):
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    acc = np.zeros_like(v)
    for k in range(3):
        np.add.at(acc, f[:, k], fn)
    return acc / np.linalg.norm(acc, axis=1, keepdims=True)


def test_vertex_normals_area_weighted_and_batched():
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2)
    v = np.asarray(ico.vertices) * np.array([1.0, 1.5, 0.7])
    f = np.asarray(ico.faces)
    n = np.asarray(vertex_normals(jnp.asarray(v), jnp.asarray(f)))
    np.testing.assert_allclose(n, _numpy_normals(v, f), atol=1e-12)
    # outward for counter-clockwise faces
    assert np.min(np.sum(n * v, axis=1)) > 0
    batched = vertex_normals(jnp.stack([jnp.asarray(v), 2 * jnp.asarray(v)])[None], jnp.asarray(f))
    assert batched.shape == (1, 2) + v.shape
    np.testing.assert_allclose(np.asarray(batched[0, 1]), n, atol=1e-12)


def test_vertex_normals_nan_safe():
    v = jnp.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [6, 6, 6]])
    f = jnp.array([[0, 1, 2], [3, 3, 4]])  # the second face is degenerate; vertex 3, 4 isolated
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.asarray(n[:3]), [[0, 0, 1]] * 3, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(n[3:]), 0.0)
    g = jax.grad(lambda v: jnp.sum(vertex_normals(v, f) * jnp.array([0.3, 0.2, 0.5])))(v)
    assert np.all(np.isfinite(np.asarray(g)))


def test_vertex_normals_gradient():
    ico = __import__("trimesh").creation.icosphere(subdivisions=0)
    v = jnp.asarray(ico.vertices) * jnp.array([1.0, 1.5, 0.7])
    f = jnp.asarray(ico.faces)
    check_grads(lambda v: vertex_normals(v, f), (v,), order=1, modes=("fwd", "rev"), eps=1e-6)


def test_vertex_normals_bad_shape():
    with pytest.raises(ValueError, match=r"vertices must have shape \(\*batch, V, 3\)"):
        vertex_normals(jnp.zeros((4, 2)), jnp.zeros((1, 3), int))
    with pytest.raises(ValueError, match=r"faces must have shape \(F, 3\)"):
        vertex_normals(jnp.zeros((4, 3)), jnp.zeros((3,), int))


def test_face_indices_out_of_range_are_named_not_wrapped_or_clamped():
    """Surface cast faces to int32 before checking them (an index of 2**32 became vertex 0),
    and vertex_normals gathered past the last vertex (JAX clamps) or before the first (JAX
    wraps a negative index), giving another triangle's normal without a word."""
    args = dict(vertices=np.eye(4, 3), weights=np.eye(4, 20))
    with pytest.raises(ValueError, match=r"faces index vertices out of range \[0, 4\): min 1, max 4294967296"):
        Surface(faces=np.array([[1, 2, 2**32]], np.int64), **args)
    for faces in (np.array([[True, False, True]]), np.array([["0", "1", "2"]])):  # taken as 1, 0, 1; a NumPy TypeError
        with pytest.raises(ValueError, match=rf"faces must hold integer vertex indices, got dtype {faces.dtype}"):
            Surface(faces=faces, **args)
    v = jnp.asarray(np.eye(4, 3))
    for bad, match in (([[0, 1, 4]], r"min 0, max 4$"), ([[0, 1, -1]], r"min -1, max 1$")):
        with pytest.raises(ValueError, match=r"faces index vertices out of range \[0, 4\): " + match):
            vertex_normals(v, jnp.asarray(bad))
    with pytest.raises(ValueError, match=r"faces must hold integer vertex indices, got dtype float"):
        vertex_normals(v, jnp.asarray([[0.0, 1.0, 2.0]]))
    # traced faces are not checked (a Surface's are, when it is built)
    out = jax.jit(vertex_normals)(v, jnp.asarray([[0, 1, 2]]))
    np.testing.assert_allclose(np.asarray(out[:3]), np.asarray(vertex_normals(v, np.array([[0, 1, 2]])))[:3])
