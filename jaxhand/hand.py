"""The whole hand: skeleton + spring dynamics + joint limits + skin surface.

`Hand.pose(theta)` is the model end to end: forward kinematics, linear-blend skinning and
vertex normals, one pure function of the 25 joint angles (batched, jit, grad).
`default_hand()` builds the embedded default (the WebXR generic right hand, scanned from both
sides by the simulator and rebuilt into a surface, cached on disk). `export_mesh` writes any
posed surface through trimesh.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from .dynamics import Dynamics
from .equilibrium import complete_posture, natural_posture
from .files import atomic_path
from .kinematics import Kinematics, forward_kinematics, skinning_transforms
from .limits import JointLimits
from .skeleton import Skeleton
from .skinning import skin
from .surface import Surface, vertex_normals

__all__ = ["Hand", "default_hand", "export_mesh", "cache_dir", "MESH_FORMATS"]

MESH_FORMATS = (".obj", ".ply", ".glb")
"""File extensions `export_mesh` writes."""


class Hand(eqx.Module):
    """A complete hand model.

    **Fields:**

    - `skeleton`: the `Skeleton` (joint frames, bone lengths); the surface's rest pose is the
      skeleton at ``theta = 0``.
    - `dynamics`: the `Dynamics` (springs K, couplings A, W, c) of the natural posture.
    - `limits`: `JointLimits` or None.
    - `surface`: the `Surface` (rest vertices in the skeleton's world frame, faces, weights over
      the 20 joint frames).
    """

    skeleton: Skeleton
    dynamics: Dynamics
    limits: JointLimits | None
    surface: Surface

    @property
    def faces(self) -> Int[Array, "F 3"]:
        """(F, 3) int32 triangles of the surface."""
        return self.surface.faces

    def kinematics(self, theta: Float[Array, "*batch 25"], root: Float[Array, "*batch 4 4"] | None = None) -> Kinematics:
        """`forward_kinematics` of the hand's skeleton (joint transforms, tips, keypoints)."""
        return forward_kinematics(self.skeleton, theta, root)

    def posed_vertices(
        self, theta: Float[Array, "*batch 25"], root: Float[Array, "*batch 4 4"] | None = None
    ) -> Float[Array, "*batch V 3"]:
        """Posed vertex positions only (see `pose`); (*batch, V, 3) [m], world frame."""
        return skin(self.surface, skinning_transforms(self.skeleton, theta, root))

    def pose(
        self, theta: Float[Array, "*batch 25"], root: Float[Array, "*batch 4 4"] | None = None
    ) -> tuple[Float[Array, "*batch V 3"], Float[Array, "*batch V 3"]]:
        """The posed skin surface.

        **Arguments:**

        - `theta`: (*batch, 25) joint angles [rad], `DOF_NAMES` order.
        - `root`: optional (*batch, 4, 4) rigid world transform of the whole hand.

        **Returns:** `(vertices, normals)`, each (*batch, V, 3): positions [m] and unit
        area-weighted normals, in the world frame. Faces are `hand.faces`.
        """
        vertices = self.posed_vertices(theta, root)
        return vertices, vertex_normals(vertices, self.surface.faces)

    def natural(self, tau_hat: Float[Array, "*batch 25"]) -> Float[Array, "*batch 25"]:
        """The natural posture under direct inputs `tau_hat` (*batch, 25) [N·m]:
        `natural_posture(hand.dynamics, tau_hat, limits=hand.limits)`. **Returns:** theta [rad]."""
        return natural_posture(self.dynamics, tau_hat, limits=self.limits)

    def complete(
        self,
        known_mask: Bool[Array, "*batch 25"],
        known_values: Float[Array, "*batch 25"],
        tau_hat: Float[Array, "*batch 25"] | None = None,
    ) -> Float[Array, "*batch 25"]:
        """The whole posture from some known angles (`complete_posture` with the hand's
        dynamics and limits). **Returns:** theta (*batch, 25) [rad]."""
        return complete_posture(self.dynamics, known_mask, known_values, tau_hat, limits=self.limits)

    def export(self, path: str | os.PathLike, theta: Float[Array, "25"] | None = None, root=None) -> Path:
        """Write the hand posed at `theta` (default: rest) as OBJ, PLY or GLB, with its vertex
        normals (see `export_mesh`). **Returns:** the path written."""
        if theta is None:
            theta = jnp.zeros(25, self.surface.vertices.dtype)
        if jnp.ndim(theta) != 1:
            raise ValueError(f"export: theta must have shape (25,) (one posture), got {jnp.shape(theta)}")
        vertices, normals = self.pose(theta, root)
        return export_mesh(path, vertices, self.surface.faces, normals)

    def scaled(self, factor: float) -> Hand:
        """The same hand scaled by `factor` about its wrist (skeleton and surface together)."""
        if not factor > 0:
            raise ValueError(f"scaled: factor must be positive, got {factor}")
        wrist = self.skeleton.offsets[0]
        v = wrist + factor * (self.surface.vertices - wrist)
        return eqx.tree_at(
            lambda h: (h.skeleton, h.surface.vertices), self, (self.skeleton.scaled(factor), v)
        )

    def mirrored(self) -> Hand:
        """The mirror-image hand (right <-> left) reflected through the world plane x = 0; the
        same theta gives the mirror-image posture (see `Skeleton.mirrored`)."""
        v = self.surface.vertices * jnp.array([-1.0, 1.0, 1.0], self.surface.vertices.dtype)
        surface = Surface(v, self.surface.faces[:, ::-1], self.surface.weights)  # keep faces outward
        return Hand(self.skeleton.mirrored(), self.dynamics, self.limits, surface)


# ------------------------------------------------------------------------------------------
# Export
# ------------------------------------------------------------------------------------------


def export_mesh(
    path: str | os.PathLike,
    vertices: Float[Array, "V 3"],
    faces: Int[Array, "F 3"],
    normals: Float[Array, "V 3"] | None = None,
) -> Path:
    """Write one (posed) surface as OBJ, PLY or GLB through trimesh, atomically.

    The file appears complete or not at all (written to a temporary name, then renamed).
    Vertex order is kept (no merging or reordering).

    **Arguments:**

    - `path`: target file; its extension picks the format (``.obj``, ``.ply``, ``.glb``).
    - `vertices`: (V, 3) positions [m] (one mesh; index a batch first).
    - `faces`: (F, 3) int triangles.
    - `normals`: optional (V, 3) vertex normals to store.

    **Returns:** the path written.

    **Raises:** `ValueError` for another extension or wrong shapes.
    """
    import trimesh

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in MESH_FORMATS:
        raise ValueError(f"export_mesh: unsupported file extension {path.suffix!r}; expected one of {MESH_FORMATS}")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"export_mesh: vertices must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"export_mesh: faces must have shape (F, 3), got {f.shape}")
    kwargs: dict[str, Any] = {}
    if normals is not None:
        n = np.asarray(normals, dtype=np.float64)
        if n.shape != v.shape:
            raise ValueError(f"export_mesh: normals must have shape {v.shape}, got {n.shape}")
        kwargs["vertex_normals"] = n
    mesh = trimesh.Trimesh(vertices=v, faces=f.astype(np.int64), process=False, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    with_normals = normals is not None
    options = {".obj": {"include_normals": with_normals}, ".ply": {"vertex_normal": with_normals}, ".glb": {"include_normals": with_normals}}
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        mesh.export(fh, file_type=ext[1:], **options[ext])
    return path


# ------------------------------------------------------------------------------------------
# The embedded default hand
# ------------------------------------------------------------------------------------------

CACHE_ENV = "JAXHAND_CACHE_DIR"


def cache_dir() -> Path:
    """Where `default_hand` caches built surfaces: ``$JAXHAND_CACHE_DIR`` if set, else the
    platform's user cache directory for jaxhand (platformdirs)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("jaxhand", appauthor=False))


def _package_version() -> str:
    from . import __version__

    return __version__


def _data_digest() -> str:
    """Digest of what the built surface depends on besides the settings: the vendored replica
    and the source of the scan and surface-building code (so a changed builder never serves a
    stale cache, even between releases)."""
    from .skeleton import default_data_path

    h = hashlib.sha256(default_data_path("right.glb").read_bytes())
    here = Path(__file__).resolve().parent
    for name in ("scan/__init__.py", "scan/range_scan.py", "scan/simulator.py", "scan/registration.py", "surface_build.py", "gltf.py", "skeleton.py"):
        try:
            h.update((here / name).read_bytes())
        except OSError:
            h.update(name.encode())
    return h.hexdigest()[:16]


def _cache_key(settings: dict[str, Any]) -> str:
    payload = json.dumps(
        {"version": _package_version(), "data": _data_digest(), **settings}, sort_keys=True, default=repr
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:24]


def _load_cached(file: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None:
    try:
        with np.load(file, allow_pickle=False) as z:
            v, f, w = z["vertices"], z["faces"], z["weights"]
            meta = json.loads(str(z["meta"])) if "meta" in z else {}
        Surface(v, f, w)  # validates shapes and values
        return v, f, w, meta
    except Exception as err:  # corrupted, truncated, stale layout: rebuild
        warnings.warn(f"default_hand: ignoring unreadable cache file {file} ({err}); rebuilding", stacklevel=3)
        return None


def _save_cached(file: Path, v, f, w, meta: dict) -> None:
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(file) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, vertices=v, faces=f, weights=w, meta=np.array(json.dumps(meta, default=repr)))
    except OSError as err:  # read-only home and the like: run uncached
        warnings.warn(f"default_hand: could not write the cache file {file} ({err})", stacklevel=3)


def _builder():
    """`surface_from_scans` of the range-scan pipeline, or None where this installation lacks it."""
    try:
        from .scan import scan_replica  # noqa: F401
        from .surface_build import surface_from_scans
    except ImportError:
        return None
    return surface_from_scans


def _build_surface(method: str | None, settings: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    import trimesh

    from .scan import scan_replica
    from .skeleton import default_data_path, default_skeleton

    surface_from_scans = _builder()
    replica = trimesh.load(default_data_path("right.glb"), force="mesh", process=False)
    scan_kw = {k: settings[k] for k in ("resolution", "noise", "seed") if k in settings}
    palm, back = scan_replica(replica, **scan_kw)
    build_kw = {k: v for k, v in settings.items() if k not in scan_kw}
    if method is not None:
        build_kw["method"] = method
    build = surface_from_scans(palm, back, default_skeleton(), **build_kw)  # a SurfaceBuild
    meta = {"source": "scan", "report": dict(build.report)}
    return np.asarray(build.vertices, np.float64), np.asarray(build.faces, np.int32), np.asarray(build.weights, np.float64), meta


def _glb_surface() -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    from .gltf import gltf_rest_vertices, read_gltf_skin
    from .skeleton import default_data_path

    s = read_gltf_skin(default_data_path("right.glb"))
    return gltf_rest_vertices(s), s.faces, s.frame_weights(), {"source": "gltf"}


def default_hand(
    *,
    method: str | None = None,
    cache: bool = True,
    source: str = "scan",
    dtype=None,
    **settings: Any,
) -> Hand:
    """The embedded default hand: the WebXR generic right hand (``jaxhand/data/right.glb``, MIT)
    scanned from both sides by the range-finder simulator and rebuilt into a `Surface`, with
    `default_skeleton()`, `default_dynamics()` and `default_limits()`.

    The built surface is cached on disk (`cache_dir()`, overridable with ``$JAXHAND_CACHE_DIR``),
    keyed by the settings, the package version, the vendored file and the source of the builder,
    so a second call (in any process) only reads a small ``.npz``. A corrupted cache file is
    rebuilt (with a warning).

    **Arguments:**

    - `method`: surface-building method passed to the builder (None: the builder's default).
    - `cache`: read and write the disk cache.
    - `source`: ``"scan"`` (the range-scan pipeline) or ``"gltf"`` (the file's own artist mesh
      and weights, as `load_gltf_hand`). If the scan pipeline is not available in this
      installation, ``"scan"`` falls back to ``"gltf"`` with a warning.
    - `dtype`: floating dtype of the model's arrays (default: JAX's default float).
    - `settings`: further options of the scanner (``resolution``, ``noise``, ``seed``) and of the
      surface builder; they are part of the cache key.

    **Returns:** a `Hand`.
    """
    from .dynamics import default_dynamics
    from .limits import default_limits
    from .skeleton import default_skeleton

    if source not in ("scan", "gltf"):
        raise ValueError(f"default_hand: source must be 'scan' or 'gltf', got {source!r}")
    if source == "scan" and _builder() is None:
        warnings.warn(
            "default_hand: the range-scan surface builder is not available; using the glTF file's own mesh",
            stacklevel=2,
        )
        source = "gltf"
    if source == "gltf" and (method is not None or settings):
        raise ValueError("default_hand: method and scan settings apply only to source='scan'")
    key_settings = {"source": source, "method": method, **settings}
    file = cache_dir() / f"default_hand-{_cache_key(key_settings)}.npz"
    loaded = _load_cached(file) if cache and file.exists() else None
    if loaded is None:
        loaded = _build_surface(method, settings) if source == "scan" else _glb_surface()
        if cache:
            _save_cached(file, *loaded)
    v, f, w, _ = loaded
    dtype = dtype or jnp.result_type(float)
    surface = Surface(jnp.asarray(v, dtype), f, jnp.asarray(w, dtype))
    skel = default_skeleton()
    skel = Skeleton(
        jnp.asarray(skel.offsets, dtype), jnp.asarray(skel.rest_rotations, dtype), jnp.asarray(skel.tip_offsets, dtype), side=skel.side
    )
    return Hand(skeleton=skel, dynamics=default_dynamics(dtype), limits=default_limits(dtype), surface=surface)
