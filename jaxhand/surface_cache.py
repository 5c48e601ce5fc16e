"""The disk cache of built surfaces (`jaxhand.default_hand`), trusting nothing it reads.

Each entry is one ``.npz`` holding the surface's ``vertices`` (V, 3) float64, ``faces`` (F, 3)
int32 and ``weights`` (V, 20) float64, and a JSON ``meta`` record with

- ``key``: everything the surface depends on (the cache format, the package version, a digest
  of the vendored replica and of the builder's source, the builder's settings and the ray
  backend that cast the scans: embree or trimesh's own triangle intersector);
- ``content``: the SHA-256 of the three arrays (dtype, shape and bytes).

`load_surface` serves an entry only when its key equals the one asked for, its content hash
matches its arrays, and the arrays make a valid `Surface` (finite vertices, faces in range,
weights non-negative summing to 1); anything else (a truncated or foreign file, scaled
vertices, shuffled faces, a NaN) is reported with a warning and the caller rebuilds. This
guards against corruption and stale or mixed-up files, not against someone who can write your
cache folder on purpose (they could as well edit the installed package).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .files import atomic_path
from .surface import Surface

__all__ = ["CACHE_ENV", "CACHE_FORMAT", "KEEP_ENTRIES", "cache_dir", "content_digest", "cache_file", "load_surface", "save_surface"]

CACHE_ENV = "JAXHAND_CACHE_DIR"
"""Environment variable that overrides `cache_dir`."""

KEEP_ENTRIES = 4
"""Entries kept per name prefix (``default_hand-*``): each build of other sources or settings
writes a new one, and past this many the least recently used are deleted."""

CACHE_FORMAT = 2
"""Version of the entry layout; part of every key (format 1 entries had no content hash)."""

_ARRAYS = (("vertices", np.float64), ("faces", np.int32), ("weights", np.float64))


def cache_dir() -> Path:
    """Where built surfaces are cached: ``$JAXHAND_CACHE_DIR`` if set, else the platform's user
    cache directory for jaxhand (platformdirs)."""
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    import platformdirs

    return Path(platformdirs.user_cache_dir("jaxhand", appauthor=False))


def _canonical(key: dict[str, Any]) -> str:
    return json.dumps(key, sort_keys=True, default=repr)


def cache_file(prefix: str, key: dict[str, Any]) -> Path:
    """The entry's path in `cache_dir()`: ``{prefix}-{digest of key}.npz``."""
    return cache_dir() / f"{prefix}-{hashlib.sha256(_canonical(key).encode()).hexdigest()[:24]}.npz"


def content_digest(vertices, faces, weights) -> str:
    """SHA-256 (hex) of the three arrays: names, dtypes, shapes and bytes."""
    h = hashlib.sha256()
    for (name, _), arr in zip(_ARRAYS, (vertices, faces, weights)):
        a = np.ascontiguousarray(arr)
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def load_surface(file: Path, key: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict] | None:
    """``(vertices, faces, weights, meta)`` of the entry `file` if it is exactly the one `key`
    names and intact; None (with a warning) otherwise, and None silently if it does not exist."""
    if not file.exists():
        return None
    try:
        with np.load(file, allow_pickle=False) as z:
            arrays = []
            for name, dtype in _ARRAYS:
                a = z[name]
                if a.dtype != dtype:
                    raise ValueError(f"{name} has dtype {a.dtype}, expected {np.dtype(dtype)}")
                arrays.append(a)
            meta = json.loads(str(z["meta"]))
        if not isinstance(meta, dict):
            raise ValueError("its meta record is not a JSON object")
        if _canonical(meta.get("key")) != _canonical(key):
            raise ValueError("it was built from other settings, sources or versions")
        if meta.get("content") != content_digest(*arrays):
            raise ValueError("its arrays do not match their content hash")
        Surface(*arrays)  # shapes and values (finite vertices, faces in range, weights)
    except Exception as err:  # corrupted, truncated, foreign, tampered or stale: rebuild
        warnings.warn(f"default_hand: ignoring unreadable cache file {file} ({err}); rebuilding", stacklevel=3)
        return None
    with contextlib.suppress(OSError):
        os.utime(file)  # used now (see `KEEP_ENTRIES`)
    return arrays[0], arrays[1], arrays[2], meta


def save_surface(file: Path, vertices, faces, weights, key: dict[str, Any], meta: dict[str, Any]) -> None:
    """Write an entry atomically (with its key and content hash); a folder that cannot be
    written only warns (the caller runs uncached)."""
    arrays = [np.ascontiguousarray(a, dtype) for a, (_, dtype) in zip((vertices, faces, weights), _ARRAYS)]
    record = {**meta, "key": key, "content": content_digest(*arrays)}
    try:
        file.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(file) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, vertices=arrays[0], faces=arrays[1], weights=arrays[2], meta=np.array(json.dumps(record, default=repr)))
    except OSError as err:  # read-only home and the like
        warnings.warn(f"default_hand: could not write the cache file {file} ({err})", stacklevel=3)
        return
    _prune(file)


def _prune(file: Path) -> None:
    """Delete all but the `KEEP_ENTRIES` most recently used entries of `file`'s prefix."""
    prefix = file.name.rsplit("-", 1)[0]
    try:
        entries = [(p.stat().st_mtime, p) for p in file.parent.glob(f"{prefix}-*.npz") if p.name.rsplit("-", 1)[0] == prefix]
    except OSError:
        return
    for _, old in sorted(entries, reverse=True)[KEEP_ENTRIES:]:
        if old != file:
            with contextlib.suppress(OSError):
                old.unlink()
