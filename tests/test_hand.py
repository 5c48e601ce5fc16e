"""Hand (skeleton + dynamics + surface), export and the cached default hand (issue 3)."""

import os
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand.hand as hand_mod
from jaxhand.compilation_cache import cacheable_jit
from jaxhand.equilibrium import complete_posture, natural_posture
from jaxhand.hand import Hand, default_hand, export_mesh, load_gltf_hand
from jaxhand.skeleton import default_data_path, dof_index
from jaxhand.surface import Surface


@pytest.fixture(scope="module")
def glb_hand():
    return load_gltf_hand(default_data_path("right.glb"))


@pytest.fixture(scope="module")
def small_hand(glb_hand):
    """The glb hand cut down to every 12th face (about 190 faces on 500 vertices), for the
    gradient checks: whole triangles, so its normals and silhouette mean something (keeping every
    7th vertex instead left 2 faces)."""
    faces = np.asarray(glb_hand.faces)[::12]
    keep = np.unique(faces)
    remap = -np.ones(glb_hand.surface.num_vertices, int)
    remap[keep] = np.arange(len(keep))
    s = Surface(glb_hand.surface.vertices[keep], remap[faces], glb_hand.surface.weights[keep])
    return Hand(glb_hand.skeleton, glb_hand.dynamics, glb_hand.limits, s)


# cacheable_jit: stored by the persistent compilation cache (a jax.jit program holding jaxhand's
# checks has host callbacks and is compiled again in every process)
_pose = cacheable_jit(lambda h, theta, root=None: h.pose(theta, root))
_posed_vertices = cacheable_jit(lambda h, theta, root=None: h.posed_vertices(theta, root))


def _theta(seed=0, scale=0.4):
    return jnp.asarray(np.random.default_rng(seed).uniform(-scale, scale, 25))


def test_pose_batched_and_jit(glb_hand):
    theta = jnp.stack([_theta(0), _theta(1), jnp.zeros(25)]).reshape(3, 1, 25)
    v, n = jax.jit(lambda h, t: h.pose(t))(glb_hand, theta)
    V = glb_hand.surface.num_vertices
    assert v.shape == n.shape == (3, 1, V, 3)
    v0, n0 = _pose(glb_hand, theta[0, 0])
    np.testing.assert_allclose(np.asarray(v[0, 0]), np.asarray(v0), atol=1e-12)
    np.testing.assert_allclose(np.asarray(n[0, 0]), np.asarray(n0), atol=1e-12)
    np.testing.assert_allclose(np.asarray(v[2, 0]), np.asarray(glb_hand.surface.vertices), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(n), axis=-1), 1.0, atol=1e-9)


def test_root_moves_the_whole_hand_rigidly(glb_hand):
    from scipy.spatial.transform import Rotation

    root = np.eye(4)
    root[:3, :3] = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix()
    root[:3, 3] = [0.1, -0.2, 0.3]
    theta = _theta(2)
    v, n = _pose(glb_hand, theta)
    vr, nr = _pose(glb_hand, theta, jnp.asarray(root))
    np.testing.assert_allclose(np.asarray(vr), np.asarray(v) @ root[:3, :3].T + root[:3, 3], atol=1e-12)
    np.testing.assert_allclose(np.asarray(nr), np.asarray(n) @ root[:3, :3].T, atol=1e-10)


_EPS = 1e-6


@cacheable_jit
def _derivatives(f, x, v, u):
    """J v (forward mode), central differences along v, and Jᵀu (reverse mode) of f at x."""
    _, jv = jax.jvp(f, (x,), (v,))
    fd = jax.tree.map(lambda a, b: (a - b) / (2 * _EPS), f(x + _EPS * v), f(x - _EPS * v))
    _, pullback = jax.vjp(f, x)
    return jv, fd, pullback(u)[0]


def _check_derivatives(f, x, seed):
    """Random-direction checks in float64 (optimistix's style): J v against central differences
    and <u, J v> against <Jᵀu, v>, in two directions; one compilation per `f`."""
    rng = np.random.default_rng(seed)
    out = jax.eval_shape(f, x)
    for _ in range(2):
        v = jnp.asarray(rng.normal(size=x.shape))
        u = jax.tree.map(lambda o: jnp.asarray(rng.normal(size=o.shape)), out)
        jv, fd, ju = _derivatives(f, x, v, u)
        for a, b in zip(jax.tree.leaves(jv), jax.tree.leaves(fd)):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-7)
        lhs = sum(float(jnp.vdot(a, b)) for a, b in zip(jax.tree.leaves(u), jax.tree.leaves(jv)))
        np.testing.assert_allclose(lhs, float(jnp.vdot(ju, v)), rtol=1e-9)


class _PoseOf(eqx.Module):
    """h.pose as a function of θ alone (a Module, so one compilation serves both points)."""

    hand: Hand

    def __call__(self, theta):
        return self.hand.pose(theta)


class _VerticesOfRoot(eqx.Module):
    hand: Hand
    theta: jax.Array

    def __call__(self, root):
        return self.hand.posed_vertices(self.theta, root)


def test_pose_gradient_wrt_theta(small_hand):
    """At θ = 0, at a generic posture and on both joint limits (vertices and normals)."""
    lower, upper = small_hand.limits.lower, small_hand.limits.upper
    for seed, theta in ((0, jnp.zeros(25)), (1, _theta(3)), (5, lower), (6, upper)):
        _check_derivatives(_PoseOf(small_hand), theta, seed)


class _SilhouetteLossOf(eqx.Module):
    """The soft silhouette's losses (squared error and IoU) of the posed hand against a mask."""

    hand: Hand
    cameras: object
    target: jax.Array

    def __call__(self, theta):
        from jaxhand.silhouette import silhouette_loss, soft_silhouette

        pred = soft_silhouette(self.hand.posed_vertices(theta), self.hand.faces, self.cameras, sigma=1.0)
        return jnp.stack([silhouette_loss(pred, self.target), silhouette_loss(pred, self.target, kind="iou")])


def test_silhouette_loss_gradient_through_the_hand(small_hand):
    """θ → posed vertices → soft silhouette → loss, in float64 against central differences: at
    θ = 0 and on both joint limits (the mask is the hand's at mid-range)."""
    from jaxhand.camera import default_views
    from jaxhand.silhouette import soft_silhouette

    lower, upper = small_hand.limits.lower, small_hand.limits.upper
    cams = default_views(small_hand.posed_vertices(jnp.zeros(25)), n=2, width=20, height=20)
    mid = 0.5 * (lower + upper)
    target = (soft_silhouette(small_hand.posed_vertices(mid), small_hand.faces, cams, sigma=0.01) >= 0.5).astype(float)
    f = _SilhouetteLossOf(small_hand, cams, target)
    for seed, theta in ((0, jnp.zeros(25)), (1, lower), (2, upper)):
        _check_derivatives(f, theta, seed)


def test_pose_gradient_wrt_root(small_hand):
    root = jnp.eye(4).at[:3, 3].set(jnp.array([0.01, 0.02, -0.03]))
    _check_derivatives(_VerticesOfRoot(small_hand, _theta(4)), root, 2)


def test_natural_and_complete_delegate(glb_hand):
    tau = jnp.zeros(25).at[dof_index("I3x")].set(0.05)
    np.testing.assert_allclose(
        np.asarray(glb_hand.natural(tau)), np.asarray(natural_posture(glb_hand.dynamics, tau, limits=glb_hand.limits))
    )
    mask = jnp.zeros(25, bool).at[dof_index("M3x")].set(True)
    values = jnp.zeros(25).at[dof_index("M3x")].set(0.8)
    theta = glb_hand.complete(mask, values)
    np.testing.assert_allclose(
        np.asarray(theta), np.asarray(complete_posture(glb_hand.dynamics, mask, values, limits=glb_hand.limits))
    )
    assert float(theta[dof_index("M3x")]) == pytest.approx(0.8)


def test_mirrored_hand_is_the_mirror_image(glb_hand):
    theta = _theta(5)
    left = glb_hand.mirrored()
    assert left.skeleton.side == "left"
    v, n = _pose(glb_hand, theta)
    vl, nl = _pose(left, theta)
    flip = np.array([-1.0, 1.0, 1.0])
    np.testing.assert_allclose(np.asarray(vl), np.asarray(v) * flip, atol=1e-12)
    np.testing.assert_allclose(np.asarray(nl), np.asarray(n) * flip, atol=1e-10)  # still outward


def test_scaled_hand(glb_hand):
    big = glb_hand.scaled(1.5)
    wrist = np.asarray(glb_hand.skeleton.offsets[0])
    theta = _theta(6)
    np.testing.assert_allclose(
        np.asarray(_posed_vertices(big, theta)) - wrist, 1.5 * (np.asarray(_posed_vertices(glb_hand, theta)) - wrist), atol=1e-12
    )
    with pytest.raises(ValueError, match="factor must be positive"):
        glb_hand.scaled(0.0)
    # a (1,) factor made a batch of one skeleton under the one surface (postures gained an axis);
    # text, None and arrays of two failed in NumPy, True scaled by 1
    for factor in (jnp.array([1.5]), np.array([1.5, 2.0]), "2", None, True, 1 + 2j):
        with pytest.raises(ValueError, match=r"^scaled: factor must be a positive finite number, got "):
            glb_hand.scaled(factor)


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_export_round_trip(glb_hand, tmp_path, ext):
    import trimesh

    v, n = _pose(glb_hand, _theta(7))
    path = export_mesh(tmp_path / f"posed{ext}", v, glb_hand.faces, n)
    assert sorted(os.listdir(tmp_path)) == [f"posed{ext}"]  # no temporary left behind
    mesh = trimesh.load(path, force="mesh", process=False)
    assert len(mesh.vertices) == v.shape[0]
    assert len(mesh.faces) == glb_hand.faces.shape[0]
    np.testing.assert_allclose(mesh.vertices, np.asarray(v), atol=1e-6)


def test_hand_export(small_hand, tmp_path):
    import trimesh

    path = small_hand.export(tmp_path / "rest.ply")
    mesh = trimesh.load(path, process=False)
    np.testing.assert_allclose(mesh.vertices, np.asarray(small_hand.surface.vertices), atol=1e-6)
    with pytest.raises(ValueError, match=r"theta must have shape \(25,\)"):
        small_hand.export(tmp_path / "x.obj", jnp.zeros((2, 25)))
    # a batch of one root once failed as export_mesh's "vertices must have shape (V, 3)"
    with pytest.raises(ValueError, match=r"export: root must have shape \(4, 4\) \(one posture\), got \(1, 4, 4\)"):
        small_hand.export(tmp_path / "x.obj", None, jnp.eye(4)[None])


def test_export_errors(glb_hand, tmp_path):
    v = glb_hand.surface.vertices
    with pytest.raises(ValueError, match=r"unsupported file extension '\.stl'"):
        export_mesh(tmp_path / "x.stl", v, glb_hand.faces)
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\)"):
        export_mesh(tmp_path / "x.obj", v[None], glb_hand.faces)
    with pytest.raises(ValueError, match=r"normals must have shape"):
        export_mesh(tmp_path / "x.obj", v, glb_hand.faces, v[:3])
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb"])
def test_export_refuses_bad_meshes_and_keeps_the_good_file(glb_hand, tmp_path, ext):
    """Item 13: NaN vertices, indices past V, negative and fractional indices were written,
    replacing a good file."""
    v = np.asarray(glb_hand.surface.vertices)
    f = np.asarray(glb_hand.faces)
    good = export_mesh(tmp_path / f"hand{ext}", v, f)
    before = good.read_bytes()
    nan_v = v.copy()
    nan_v[5, 0] = np.nan
    inf_n = np.ones_like(v)
    inf_n[3] = np.inf
    past, negative, fractional = f.copy(), f.copy(), f.astype(float)
    past[0, 0] = len(v)
    negative[0, 1] = -1
    fractional[0, 2] += 0.5
    cases = [
        ((nan_v, f, None), r"vertices contain NaN or inf \(1 vertices, first \[5\]\)"),
        ((v, past, None), rf"faces index vertices out of range \[0, {len(v)}\): min 0, max {len(v)}"),
        ((v, negative, None), r"faces index vertices out of range .* min -1"),
        ((v, fractional, None), r"faces must hold integer vertex indices"),
        ((v, f.astype(str), None), r"faces must hold integer vertex indices, got dtype"),
        ((v, f, inf_n), r"normals contain NaN or inf"),
    ]
    for args, match in cases:
        with pytest.raises(ValueError, match=match):
            export_mesh(good, *args)
    assert good.read_bytes() == before
    assert sorted(os.listdir(tmp_path)) == [f"hand{ext}"]
    # integral float indices are fine (the same as ints)
    export_mesh(tmp_path / f"float{ext}", v, f.astype(float))


def test_glb_refuses_zero_normals(glb_hand, tmp_path):
    """glTF requires unit NORMAL vectors: a zero normal (a vertex on no triangle) was stored as
    it was, in a file validators reject."""
    v = np.asarray(glb_hand.surface.vertices)
    n = np.array(glb_hand.surface.normals())
    n[7] = 0.0
    with pytest.raises(ValueError, match=r"a \.glb file needs unit normals, 1 are zero \(first \[7\]"):
        export_mesh(tmp_path / "zero.glb", v, glb_hand.faces, n)
    assert os.listdir(tmp_path) == []
    export_mesh(tmp_path / "zero.ply", v, glb_hand.faces, n)  # PLY and OBJ store them as they are


_GLB_SURFACE = hand_mod._glb_surface


def test_cache_key_depends_on_settings_and_sources(monkeypatch):
    k = hand_mod._cache_key({"source": "scan", "method": None})
    assert k == hand_mod._cache_key({"method": None, "source": "scan"})
    assert k != hand_mod._cache_key({"source": "scan", "method": "paper"})
    monkeypatch.setattr(hand_mod, "_package_version", lambda: "9.9.9")
    assert k != hand_mod._cache_key({"source": "scan", "method": None})
    # the ray backend that cast the scans is part of the key (embree and trimesh's own differ)
    assert k["backend"]["ray"] in ("embree", "triangle")
    monkeypatch.setattr(hand_mod, "_ray_backend", lambda: {"trimesh": "0", "ray": "other"})
    assert hand_mod._cache_key({"source": "scan", "method": None})["backend"] == {"trimesh": "0", "ray": "other"}
    assert "backend" not in hand_mod._cache_key({"source": "gltf", "method": None})


_SETUP = """
import json, logging, sys
import jax, numpy as np
import jaxhand as jh
from jaxhand.camera import camera_from_world, look_at, project
from jaxhand.dynamics import make_dynamics, with_mean
lowered = []
class Log(logging.Handler):
    def emit(self, record):
        if record.getMessage().startswith("Finished jaxpr to MLIR"):
            lowered.append(record.getMessage())
log = logging.getLogger("jax")
log.addHandler(Log()); log.setLevel(logging.WARNING); log.propagate = False
jax.config.update("jax_log_compiles", True)
hand = jh.default_hand()
cam = look_at((0.02, -0.05, 0.45), (0.0, 0.08, 0.0), (0.0, 0.0, 1.0), width=96, height=80)
points = np.asarray(hand.skeleton.offsets)[:7] + [0.01, 0.09, 0.0]
uv, depth = project(cam, points)
camera_from_world(cam, points.tolist())
with_mean(make_dynamics(np.ones(25), [("I2x", "M2x", 1.0, 0.5)]), np.full(25, 0.1))
hand.scaled(1.1)
jax.block_until_ready((hand, cam, uv, depth))
print(json.dumps({"trimesh": "trimesh" in sys.modules, "lowered": lowered, "types": [type(x).__name__ for x in (uv, cam.world_to_camera)]}))
"""


def test_a_fresh_process_sets_up_without_compiling_or_importing_trimesh():
    """What every fresh process does before its first fit: `default_hand` from the cache, a
    camera, projections of concrete points, dynamics, a scaled hand (as a track does). Concrete inputs are computed on the host
    (each eager JAX op of a new shape lowered and compiled a program: some 45 of them, 1.2 s of
    a second process's setup, several seconds with an empty cache), and the ray backend of the
    cache key is read from the installed packages (importing trimesh, with SciPy and Pillow,
    took a second). The key names the caster trimesh itself reports."""
    import json
    import subprocess
    import sys

    import trimesh
    import trimesh.ray

    assert hand_mod._ray_backend() == {"trimesh": trimesh.__version__, "ray": "embree" if trimesh.ray.has_embree else "triangle"}
    default_hand()  # the cache entry the subprocess reads
    env = {**os.environ, "JAXHAND_COMPILATION_CACHE": "off"}
    out = subprocess.run([sys.executable, "-c", _SETUP], capture_output=True, text=True, timeout=300, env=env)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["lowered"] == [] and not got["trimesh"], got
    assert got["types"] == ["ArrayImpl", "ArrayImpl"]  # JAX arrays, as before


def _rewrite_entry(file, edit, rehash=False):
    """Rewrite a cache entry as a valid npz with edited arrays (and, optionally, a matching hash)."""
    import json

    from jaxhand.surface_cache import content_digest

    with np.load(file) as z:
        arrays = {k: z[k].copy() for k in ("vertices", "faces", "weights")}
        meta = json.loads(str(z["meta"]))
    edit(arrays, meta)
    if rehash:
        meta["content"] = content_digest(arrays["vertices"], arrays["faces"], arrays["weights"])
    with open(file, "wb") as fh:
        np.savez(fh, **arrays, meta=np.array(json.dumps(meta)))


def _scale(a, m):
    a["vertices"] *= 1.1


def _shuffle(a, m):
    a["faces"] = a["faces"][np.random.default_rng(0).permutation(len(a["faces"]))]


def _nan(a, m):
    a["vertices"][17, 1] = np.nan


def _other_key(a, m):
    m["key"]["method"] = "something else"


def _no_meta_hash(a, m):
    m.pop("content")


@pytest.mark.parametrize(
    "edit, rehash",
    [(_scale, False), (_shuffle, False), (_nan, False), (_nan, True), (_other_key, False), (_no_meta_hash, False)],
    ids=["scaled", "shuffled", "nan", "nan-rehashed", "other-key", "no-hash"],
)
def test_altered_cache_entries_are_never_served(tmp_path, monkeypatch, edit, rehash):
    """Item 12: a valid npz with scaled vertices, shuffled faces or a NaN vertex was served."""
    monkeypatch.setenv("JAXHAND_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(hand_mod, "_data_digest", lambda: "fixed")
    first = default_hand(source="gltf")
    (file,) = [tmp_path / f for f in os.listdir(tmp_path) if f.endswith(".npz")]
    _rewrite_entry(file, edit, rehash)
    with pytest.warns(UserWarning, match="ignoring unreadable cache file"):
        again = default_hand(source="gltf")
    np.testing.assert_array_equal(np.asarray(again.surface.vertices), np.asarray(first.surface.vertices))
    np.testing.assert_array_equal(np.asarray(again.faces), np.asarray(first.faces))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        default_hand(source="gltf")  # rebuilt and rewritten: reads cleanly


def test_default_hand_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXHAND_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(hand_mod, "_data_digest", lambda: "fixed")  # sources may change mid-test
    first = default_hand(source="gltf")
    files = [f for f in os.listdir(tmp_path) if f.endswith(".npz")]
    assert len(files) == 1
    assert [f for f in os.listdir(tmp_path) if f.endswith(".tmp")] == []

    def no_build():
        raise AssertionError("cache miss")

    monkeypatch.setattr(hand_mod, "_glb_surface", no_build)
    second = default_hand(source="gltf")  # a hit: the builder is never called
    np.testing.assert_array_equal(np.asarray(second.surface.vertices), np.asarray(first.surface.vertices))
    np.testing.assert_array_equal(np.asarray(second.faces), np.asarray(first.faces))

    # a corrupted cache file is rebuilt, with a warning, not a crash
    monkeypatch.setattr(hand_mod, "_glb_surface", _GLB_SURFACE)
    (tmp_path / files[0]).write_bytes(b"not an npz")
    with pytest.warns(UserWarning, match="ignoring unreadable cache file"):
        third = default_hand(source="gltf")
    np.testing.assert_array_equal(np.asarray(third.surface.vertices), np.asarray(first.surface.vertices))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        default_hand(source="gltf")  # the rewritten file reads cleanly


def test_default_hand_bad_options():
    with pytest.raises(ValueError, match="source must be 'scan' or 'gltf'"):
        default_hand(source="cad")


def test_load_gltf_hand_names_dynamics_and_limits_of_the_wrong_kind():
    """They were taken and failed only on use (hand.natural: an AttributeError)."""
    path = default_data_path("right.glb")
    with pytest.raises(ValueError, match="dynamics must be a jaxhand Dynamics or None, got dict"):
        load_gltf_hand(path, dynamics={"stiffness": 1.0})
    for bad in ((0.0, 1.0), 3.0, "none"):
        with pytest.raises(ValueError, match="limits must be a JointLimits, None or 'default'"):
            load_gltf_hand(path, limits=bad)


def test_default_hand_from_scans(tmp_path, monkeypatch):
    pytest.importorskip("jaxhand.surface_build")
    monkeypatch.setenv("JAXHAND_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(hand_mod, "_data_digest", lambda: "fixed")
    hand = default_hand()
    s = hand.surface
    assert s.num_vertices > 1000 and s.num_faces > 2000
    np.testing.assert_allclose(np.asarray(s.weights).sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(_posed_vertices(hand, jnp.zeros(25))), np.asarray(s.vertices), atol=1e-12)
    monkeypatch.setattr(hand_mod, "_build_surface", lambda *a, **k: (_ for _ in ()).throw(AssertionError("miss")))
    again = default_hand()  # served from the cache
    np.testing.assert_array_equal(np.asarray(again.surface.weights), np.asarray(s.weights))


def test_default_hand_falls_back_without_the_builder(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXHAND_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(hand_mod, "_builder", lambda: None)
    with pytest.warns(UserWarning, match="range-scan surface builder is not available"):
        hand = default_hand()
    assert hand.surface.num_vertices == 1360  # the glb's own mesh


def test_float32_pose():
    h32 = load_gltf_hand(default_data_path("right.glb"), dtype=jnp.float32)
    h64 = load_gltf_hand(default_data_path("right.glb"))
    theta = _theta(8)
    v32, n32 = _pose(h32, theta.astype(jnp.float32))
    assert v32.dtype == n32.dtype == jnp.float32
    v64, n64 = _pose(h64, theta)
    np.testing.assert_allclose(np.asarray(v32), np.asarray(v64), atol=2e-6)
    np.testing.assert_allclose(np.asarray(n32), np.asarray(n64), atol=1e-3)


@pytest.mark.parametrize("dtype, shown", [(jnp.int32, "int32"), ("float16", "float16"), (np.complex64, "complex64"), ("bogus", "'bogus'")])
def test_model_dtype_must_be_float32_or_float64(dtype, shown):
    """An integer dtype was reported as the file's weights not summing to 1 (its vertices all
    zero), a complex one loaded a complex skeleton over a float64 surface."""
    for make in (lambda: load_gltf_hand(default_data_path("right.glb"), dtype=dtype), lambda: default_hand(source="gltf", cache=False, dtype=dtype)):
        with pytest.raises(ValueError, match=rf"(load_gltf_hand|default_hand): dtype must be float32 or float64, got {shown}$"):
            make()


def test_grad_reaches_model_parameters(small_hand):
    import equinox as eqx

    target = small_hand.posed_vertices(_theta(9)) + 0.01

    @cacheable_jit
    @eqx.filter_grad
    def loss_grad(h):
        return jnp.sum((h.posed_vertices(_theta(9)) - target) ** 2)

    g = loss_grad(small_hand)
    for leaf in (g.skeleton.offsets, g.skeleton.rest_rotations, g.surface.vertices, g.surface.weights):
        assert np.all(np.isfinite(np.asarray(leaf))) and np.abs(np.asarray(leaf)).max() > 0


def test_surface_cache_keeps_the_most_recently_used_entries(tmp_path, monkeypatch):
    """Each source version writes a new default_hand-*.npz; past KEEP_ENTRIES the least
    recently used go (a load marks an entry used)."""
    from jaxhand import surface_cache as sc

    monkeypatch.setenv("JAXHAND_CACHE_DIR", str(tmp_path))
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2]], np.int32)
    w = np.zeros((3, 20))
    w[:, 0] = 1.0
    (tmp_path / "other-1.npz").write_bytes(b"another prefix: left alone")
    files = []
    for i in range(sc.KEEP_ENTRIES + 2):
        files.append(sc.cache_file("default_hand", {"i": i}))
        sc.save_surface(files[-1], v, f, w, {"i": i}, {})
        os.utime(files[-1], (1e9 + i, 1e9 + i))
        if i == 0:
            assert sc.load_surface(files[0], {"i": 0}) is not None  # used now: kept below
            os.utime(files[0], (2e9, 2e9))
    left = {p.name for p in tmp_path.glob("default_hand-*.npz")}
    assert left == {files[0].name, *(p.name for p in files[-(sc.KEEP_ENTRIES - 1):])}, left
    assert (tmp_path / "other-1.npz").exists()
