"""Compile once per machine: JAX's persistent compilation cache, on by default for jaxhand.

A new Python process compiles every jitted program again; a fit that runs in milliseconds can
wait seconds for its compiler. JAX can store compiled programs on disk
(``jax_compilation_cache_dir``) and load them in later processes. **The first of jaxhand's JAX
modules to be imported turns that cache on, process-wide** (``import jaxhand`` alone imports no
JAX and changes nothing; the first name that computes, ``jaxhand.Hand``, ``jaxhand.fitting`` and
so on, does; a global side effect: every JAX program of the process, jaxhand's or not, may be
stored), in the user cache directory::

    <user cache>/jaxhand/xla-<jax version>-<jaxlib version>-jaxhand-<version>/

(``platformdirs.user_cache_dir("jaxhand")``, e.g. ``~/.cache/jaxhand`` on Linux). Turning it on
costs no compilation; importing this module before JAX does not import JAX either (the settings
are applied right after JAX's own import).

**Control.** The environment variable ``JAXHAND_COMPILATION_CACHE`` is read when the cache is
turned on:
``off`` (or ``0``, ``false``, ``no``) leaves JAX's cache alone; ``on`` (or ``1``, ``true``,
``yes``) keeps the default directory; a path moves jaxhand's cache under that directory (the
versioned subdirectory is still added; a relative path is taken from the working directory at
that moment). At run time,
`enable_compilation_cache` (optionally with a directory) and `disable_compilation_cache`.
A cache the user configured already (``jax.config.update("jax_compilation_cache_dir", ...)``
or ``JAX_COMPILATION_CACHE_DIR`` before jaxhand is imported, or
``jax_enable_compilation_cache=False``) is respected: jaxhand then changes nothing.

**What is stored.** Programs that took at least `MIN_COMPILE_TIME` seconds to compile (JAX's
default, 1 s, would leave out most of jaxhand's small programs, which together cost seconds).
JAX never stores a program that holds a host callback, and `equinox.error_if` (the runtime
checks of jaxhand and of optimistix) is one: `cacheable_jit` compiles jaxhand's own programs
with those checks turned into NaN results (no callback), and re-runs the checked program to
raise the error when a NaN comes out. Use it (instead of ``jax.jit``/``eqx.filter_jit``) for
your own functions that call jaxhand, to have them stored too. For jaxhand's own functions it
also stores the traced program (`jaxhand.program_store`), so a later process skips tracing too.

**Faults.** Each entry is written atomically (a temporary file renamed into place, so two
processes that start at once, or write the same entry, never see half a file) with a BLAKE2
digest of its key, the jax, jaxlib and jaxhand versions and its contents. An entry that is
truncated, corrupt or from other versions fails that check: it is deleted and the program is
compiled again. A directory that cannot be created or written (read-only home, full disk) turns
writing off for the process. Each fault is reported once per process, by one warning
(`CompilationCacheWarning`); the program runs on, never from a wrong or broken entry.

**Size.** The directory is kept within `MAX_CACHE_BYTES` (2 GiB; `enable_compilation_cache`'s
``max_bytes``): a write that takes it past the bound deletes the least recently used entries
(each load marks an entry used) down to three quarters of it. Entries of a jax, jaxlib or
jaxhand version no longer installed stay in their own directories until removed (delete
``<user cache>/jaxhand`` at any time to clear the cache).
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import importlib.abc
import importlib.util
import logging
import os
import sys
import tempfile
import threading
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from collections.abc import Callable

    import jax

__all__ = [
    "ENV_VAR",
    "MAX_CACHE_BYTES",
    "MIN_COMPILE_TIME",
    "CompilationCacheWarning",
    "enable_compilation_cache",
    "disable_compilation_cache",
    "compilation_cache_dir",
    "cacheable_jit",
    "checks_deferred",
    "deferred_checks",
    "error_if",
    "on_device",
    "committed",
]

ENV_VAR = "JAXHAND_COMPILATION_CACHE"
"""Environment variable read at import: ``off`` or a directory (see the module docstring)."""

MIN_COMPILE_TIME = 0.0
"""[s] Programs that compile at least this long are stored: all of them (JAX's default is 1 s;
a program of one operation compiles in ~20 ms and loads in ~2 ms)."""

MAX_CACHE_BYTES = 2 * 1024**3
"""[bytes] The default bound on the store's size: past it, the least recently used entries are
deleted, down to three quarters of it (each load of an entry marks it used)."""

_OFF_VALUES = ("off", "0", "false", "no", "none", "disable", "disabled")
_ON_VALUES = ("on", "1", "true", "yes", "enable", "enabled", "default")
_SUFFIX = ".jaxhand-xla"
_MAGIC = b"JXHXLA1\n"
_DIGEST_SIZE = 32
_logger = logging.getLogger(__name__)


class CompilationCacheWarning(UserWarning):
    """The persistent compilation cache could not be used; programs are compiled instead."""


# ----------------------------------------------------------------------------------------------
# One warning per process.

_warned = False
_warn_lock = threading.Lock()


def _warn_once(message: str) -> None:
    global _warned
    with _warn_lock:
        first, _warned = not _warned, True
    if first:
        warnings.warn(f"jaxhand compilation cache: {message}; compiling instead", CompilationCacheWarning, stacklevel=3)
    else:
        _logger.debug("compilation cache: %s", message)


# ----------------------------------------------------------------------------------------------
# The versions an entry belongs to.


def _versions() -> tuple[str, str, str]:
    import jax
    import jaxlib

    # the package's own version without importing the package (``jaxhand/__init__`` imports
    # this module's users lazily; an import here would close a cycle)
    ours = getattr(sys.modules.get(__name__.rpartition(".")[0]), "__version__", None)
    if ours is None:
        from importlib.metadata import version

        ours = version("jaxhand")
    return jax.__version__, jaxlib.__version__, ours  # pyright: ignore[reportPrivateImportUsage]  (jaxlib's documented version)


def _versioned_name() -> str:
    jax_v, jaxlib_v, ours = _versions()
    return f"xla-{jax_v}-{jaxlib_v}-jaxhand-{ours}"


def _default_root() -> Path:
    import platformdirs

    return Path(platformdirs.user_cache_dir("jaxhand"))


# ----------------------------------------------------------------------------------------------
# The store: atomic writes, verified reads.


class _VerifiedFileCache:
    """JAX's cache interface (``get``, ``put``) over one directory, with atomic writes and a
    digest over (key, versions, contents) checked on every read."""

    def __init__(self, path: Path, tag: bytes, max_bytes: int | None = None):
        self._path = path  # JAX reads ``_path`` for its log messages
        self.path = path
        self.tag = tag
        self.writable = True
        self.max_bytes = max_bytes
        self._size: int | None = None  # the directory's bytes, counted at this process's first write

    def _digest(self, key: str, payload: bytes) -> bytes:
        h = hashlib.blake2b(digest_size=_DIGEST_SIZE, person=b"jaxhand-xla")
        for part in (key.encode(), self.tag):
            h.update(len(part).to_bytes(8, "little"))
            h.update(part)
        h.update(payload)
        return h.digest()

    def _file(self, key: str) -> Path:
        if not key or "/" in key or "\\" in key or key.startswith("."):
            raise ValueError(f"unexpected cache key {key!r}")
        return self.path / f"{key}{_SUFFIX}"

    def get(self, key: str) -> bytes | None:
        file = self._file(key)
        try:
            data = file.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as e:
            _warn_once(f"cannot read {file} ({e})")
            return None
        head = len(_MAGIC) + _DIGEST_SIZE
        payload = data[head:]
        if len(data) < head or data[: len(_MAGIC)] != _MAGIC or data[len(_MAGIC) : head] != self._digest(key, payload):
            _warn_once(f"entry {file.name} is truncated, corrupt or from other versions (deleted)")
            with contextlib.suppress(OSError):
                file.unlink()
            return None
        if self.max_bytes is not None and self.writable:
            with contextlib.suppress(OSError):
                os.utime(file)  # used now: the least recently used entries go first
        return payload

    def put(self, key: str, value: bytes) -> None:
        if not self.writable:
            return
        file = self._file(key)
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(dir=self.path, prefix=".tmp-", suffix=_SUFFIX)
            with os.fdopen(fd, "wb") as f:
                f.write(_MAGIC)
                f.write(self._digest(key, value))
                f.write(value)
            os.replace(tmp, file)  # atomic: readers see the old entry, or none, or the whole new one
            tmp = None
            self._account(len(_MAGIC) + _DIGEST_SIZE + len(value))
        except OSError as e:
            self.writable = False
            _warn_once(f"cannot write to {self.path} ({e}); new programs are not stored in this process")
        finally:
            if tmp is not None:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)

    def _entries(self) -> list[tuple[float, int, str]]:
        out = []
        with os.scandir(self.path) as it:
            for e in it:
                if e.name.endswith(_SUFFIX) and not e.name.startswith("."):
                    with contextlib.suppress(OSError):
                        st = e.stat()
                        out.append((st.st_mtime, st.st_size, e.path))
        return out

    def _account(self, added: int) -> None:
        """Keep the directory within `max_bytes`: count it once, then add each write; past the
        bound, delete the least recently used entries (other processes may be deleting too)."""
        if self.max_bytes is None:
            return
        self._size = sum(size for _, size, _ in self._entries()) if self._size is None else self._size + added
        if self._size <= self.max_bytes:
            return
        entries = sorted(self._entries())
        total = sum(size for _, size, _ in entries)
        if total <= self.max_bytes:  # the running count over-counts (a replaced entry, another process's deletions)
            self._size = total
            return
        for _, size, path in entries:
            if total <= 0.75 * self.max_bytes:
                break
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
            total -= size
        self._size = total


class _Backend:
    """What JAX calls: jaxhand's store while ``jax_compilation_cache_dir`` still names it; JAX's
    own file cache if the user moves the directory later."""

    def __init__(self, store: _VerifiedFileCache):
        self.store = store
        self._path = store.path
        self._other: tuple[str, object] | None = None

    def _target(self):
        import jax

        current = jax.config.jax_compilation_cache_dir
        if current == str(self.store.path):
            return self.store
        if current is None:
            return None
        if self._other is None or self._other[0] != current:
            from jax._src.compilation_cache import get_file_cache

            self._other = (current, get_file_cache(current)[0])
        return self._other[1]

    def get(self, key: str):
        target = self._target()
        return None if target is None else target.get(key)

    def put(self, key: str, value: bytes) -> None:
        target = self._target()
        if target is not None:
            target.put(key, value)


# ----------------------------------------------------------------------------------------------
# Turning it on and off.

_state_lock = threading.RLock()
_active: Path | None = None
_active_store: _VerifiedFileCache | None = None


def _jax_cache_module():
    from jax._src import compilation_cache as cc  # the only way to give JAX another store

    if not all(hasattr(cc, n) for n in ("_cache", "_cache_initialized", "_cache_initialized_mutex", "reset_cache")):
        return None
    return cc


def _reset_jax_cache() -> None:
    from jax.experimental.compilation_cache import compilation_cache as public

    public.reset_cache()


def _apply(root: Path, max_bytes: int | None = MAX_CACHE_BYTES) -> Path | None:
    """Point JAX at ``root``'s versioned subdirectory with jaxhand's store; None on failure."""
    global _active, _active_store
    import jax

    # absolute: a later os.chdir would move a relative store (and JAX's keys name the directory)
    directory = Path(os.path.expanduser(str(root))).absolute() / _versioned_name()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _warn_once(f"cannot create {directory} ({e})")
        return None
    store = _VerifiedFileCache(directory, " ".join(_versions()).encode(), max_bytes)
    if not os.access(directory, os.W_OK):
        store.writable = False
        _warn_once(f"{directory} is not writable; stored programs are read, new ones are not stored")
    cc = _jax_cache_module()
    _reset_jax_cache()
    jax.config.update("jax_compilation_cache_dir", str(directory))
    if cc is not None:
        with cc._cache_initialized_mutex:
            cc._cache = _Backend(store)
            cc._cache_initialized = True
    # else: a JAX without that hook uses its own file cache in the same directory
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _active, _active_store = directory, store
    return directory


def enable_compilation_cache(path: str | os.PathLike | None = None, *, max_bytes: int | None = MAX_CACHE_BYTES) -> Path | None:
    """Store compiled programs under ``path`` (default: the user cache directory).

    **Arguments:**

    - ``path``: the cache's root directory; the programs go into its subdirectory
      ``xla-<jax>-<jaxlib>-jaxhand-<version>``. Default ``<user cache>/jaxhand``.
    - ``max_bytes``: the bound on that subdirectory's size (default `MAX_CACHE_BYTES`; None for
      none): past it, the least recently used entries are deleted.

    **Returns:** the directory programs are stored in, or None when it cannot be created
    (after one `CompilationCacheWarning`). Replaces any cache configured before, the user's
    included.
    """
    if max_bytes is not None and (isinstance(max_bytes, bool) or not isinstance(max_bytes, int) or max_bytes <= 0):
        raise ValueError(f"max_bytes: expected a positive number of bytes or None, got {max_bytes!r}")
    with _state_lock:
        return _apply(_default_root() if path is None else Path(path), max_bytes)


def disable_compilation_cache() -> None:
    """Stop storing and loading compiled programs in this process (JAX's cache off)."""
    global _active
    import jax

    with _state_lock:
        _reset_jax_cache()
        jax.config.update("jax_compilation_cache_dir", None)
        _active = None


def _program_store() -> _VerifiedFileCache | None:
    """jaxhand's store while it is JAX's cache (`jaxhand.program_store` keeps traces in it)."""
    return _active_store if compilation_cache_dir() is not None else None


def compilation_cache_dir() -> Path | None:
    """The directory jaxhand's cache stores programs in, or None (off, or the user's own)."""
    import jax

    if _active is not None and jax.config.jax_compilation_cache_dir == str(_active):
        return _active
    return None


def _enable_default() -> None:
    """At import: turn the cache on unless the environment or the user's JAX config says not."""
    import jax

    setting = os.environ.get(ENV_VAR, "").strip()
    if setting.lower() in _OFF_VALUES:
        return
    if jax.config.jax_compilation_cache_dir is not None or not jax.config.jax_enable_compilation_cache:
        return  # the user's own cache, or the user's choice of none
    with _state_lock:
        _apply(Path(setting) if setting and setting.lower() not in _ON_VALUES else _default_root())


def _enable_default_safely() -> None:
    try:
        _enable_default()
    except Exception as e:  # a cache must never stop the program
        _warn_once(f"not enabled ({type(e).__name__}: {e})")


class _AfterJaxImport(importlib.abc.MetaPathFinder):
    """Runs `_enable_default` right after ``import jax`` completes (jaxhand imported first)."""

    def find_spec(self, name, path=None, target=None):
        if name != "jax":
            return None
        with contextlib.suppress(ValueError):
            sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_enable(module):
            exec_module(module)
            _enable_default_safely()

        spec.loader.exec_module = exec_then_enable
        return spec


def _enable_at_import() -> None:
    if "jax" in sys.modules:
        _enable_default_safely()
    elif not any(isinstance(f, _AfterJaxImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterJaxImport())


# ----------------------------------------------------------------------------------------------
# Programs without host callbacks.

_DEFERRED = contextvars.ContextVar("jaxhand_checks_deferred", default=False)


def on_device(x, dtype=None) -> jax.Array:
    """``jnp.asarray(x, dtype)`` that compiles nothing for host data.

    Eagerly, ``jnp.asarray`` of a NumPy array and ``.astype`` of a JAX array each compile a small
    program per new shape and dtype, which a fresh process waits for; host data (NumPy arrays,
    scalars, lists) is converted on the host and copied with ``jax.device_put`` instead. JAX
    arrays and tracers go through ``jnp.asarray`` unchanged.

    **Arguments:** ``x``: an array-like; ``dtype``: the result's dtype (default ``x``'s, as
    ``jnp.asarray`` canonicalises it).

    **Returns:** a ``jax.Array``.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    if isinstance(x, (jax.Array, jax.core.Tracer)):
        return jnp.asarray(x, dtype)
    return jax.device_put(np.asarray(x, dtype))


def checks_deferred() -> bool:
    """True while `cacheable_jit` traces a program: jaxhand's runtime checks then set the checked
    value to NaN instead of raising through a host callback (which JAX cannot store)."""
    return _DEFERRED.get()


def error_if(x, pred, msg: str):
    """``equinox.error_if(x, pred, msg)``, or NaN where `pred` holds while `checks_deferred()`
    (a host callback would keep JAX from storing the program; `cacheable_jit` re-runs the
    program checked, which raises). Use it for the runtime checks of functions that
    `cacheable_jit` compiles."""
    import equinox as eqx

    if checks_deferred():
        return eqx.error_if(x, pred, msg, on_error="nan")
    return eqx.error_if(x, pred, msg)


_jit_key_lock = threading.Lock()
_jit_key_context: Callable[[bool], contextlib.AbstractContextManager] | None = None  # made at first use
_jit_key_made = False


def _jit_key(on: bool) -> contextlib.AbstractContextManager:
    """A context that puts `on` into the key of JAX's trace caches (``jax.make_user_context``):
    a function jitted inside (``jax.jit``, a loop body, optimistix's solvers) traced with the
    checks deferred is traced again with them on, instead of being reused without its checks."""
    global _jit_key_context, _jit_key_made
    import jax

    with _jit_key_lock:
        if not _jit_key_made:
            make = getattr(jax, "make_user_context", None)
            _jit_key_context, _jit_key_made = (make(False) if make is not None else None), True
    context = _jit_key_context
    return contextlib.nullcontext() if context is None else context(on)


@contextlib.contextmanager
def _deferring(on: bool):
    token = _DEFERRED.set(on)
    try:
        with _jit_key(on):
            yield
    finally:
        _DEFERRED.reset(token)


def deferred_checks():
    """A context in which jaxhand's runtime checks traced inside it set the checked value to NaN
    instead of raising through a host callback (as `cacheable_jit` traces its programs).

    For a program of your own (``jax.jit``, ``eqx.filter_jit``) that calls jaxhand on inputs it
    checked already: a host callback would keep JAX's persistent cache from storing it, so a
    later process would compile it again. A failed check then shows as NaN in what it guards.
    """
    return _deferring(True)


def _staged(leaves) -> bool:
    """Whether any leaf is a tracer without a concrete value (inside jit, vmap, a loop...)."""
    import jax

    tracers = [x for x in leaves if isinstance(x, jax.core.Tracer)]
    if not tracers:
        return False
    try:
        from jax._src.core import is_concrete
    except ImportError:
        return True
    return not all(is_concrete(x) for x in tracers)


def _all_finite(tree):
    import jax
    import jax.numpy as jnp

    leaves = [x for x in jax.tree_util.tree_leaves(tree) if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.inexact)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])) if leaves else jnp.asarray(True)


def cacheable_jit(fun=None, *, finite=None, cpu_compiler_options=None, **jit_options):
    """``equinox.filter_jit`` whose program the persistent compilation cache can store.

    Called with concrete arrays, ``fun`` runs compiled with jaxhand's runtime checks deferred
    (`checks_deferred`: a failed check gives NaN, no host callback); if any floating output is
    NaN or inf, it runs again with the checks on, so a failed check raises as it would under
    ``jax.jit`` (and a NaN that no check explains is returned as it is). Called inside another
    trace (``jax.jit``, ``vmap``, a loop), it traces ``fun`` with the checks as that trace has
    them: raising under the user's ``jax.jit``, deferred inside another `cacheable_jit`.

    **Arguments:**

    - ``fun``: a function of arrays and static Python values (``filter_jit``'s rules: arrays
      are traced, everything else is static). Without it, a decorator with these options.
    - ``finite``: for a function whose outputs may hold NaN or inf as answers (a standard
      error of an undetermined parameter, say), a function of the outputs giving the part
      that is finite whenever every check passed (the fitted values, say): only that part is
      tested for the re-run. Default: every floating output.
    - ``cpu_compiler_options``: XLA options (``jax.jit``'s ``compiler_options``) to compile
      with where JAX's default backend is the CPU (other backends compile with XLA's
      defaults); unlike ``jit_options``, they leave the program stored.
    - ``jit_options``: passed on to ``jax.jit`` (e.g. ``compiler_options``).

    **Returns:** the wrapped function (same signature and outputs). For jaxhand's own
    functions the traced program is stored as well (`jaxhand.program_store`): a later process
    loads it instead of tracing ``fun``.
    """
    if fun is None:
        return functools.partial(cacheable_jit, finite=finite, cpu_compiler_options=cpu_compiler_options, **jit_options)
    import equinox as eqx
    import jax

    from .program_store import StoredPrograms

    def run(deferred, with_flag, args, kwargs):
        with _deferring(deferred):
            out = fun(*args, **kwargs)
        return (out, _all_finite(out if finite is None else finite(out))) if with_flag else out

    # the program is named after `fun` (in JAX's logs and profiles)
    run.__name__ = getattr(fun, "__name__", "cacheable_jit")
    run.__qualname__ = getattr(fun, "__qualname__", run.__name__)
    if cpu_compiler_options and "compiler_options" in jit_options:
        raise ValueError("cacheable_jit: give compiler_options or cpu_compiler_options, not both")
    default = eqx.filter_jit(run, **jit_options)
    # equinox passes **jitkwargs on to jax.jit; its type overloads do not list them
    on_cpu = default if not cpu_compiler_options else eqx.filter_jit(run, compiler_options=dict(cpu_compiler_options or {}), **jit_options)  # pyright: ignore[reportCallIssue]
    with_cpu_options = lambda: bool(cpu_compiler_options) and jax.default_backend() == "cpu"

    def compiled(*a):
        return (on_cpu if with_cpu_options() else default)(*a)

    # traced once per machine (jaxhand.program_store); jit options other than the defaults
    # would not reach the stored program, so such functions are always traced
    body = lambda args, kwargs: run(True, True, args, kwargs)
    cpu_options = lambda: dict(cpu_compiler_options or {}) if with_cpu_options() else None
    stored = StoredPrograms(fun, body, _program_store, cpu_options) if not jit_options else None

    @functools.wraps(fun)
    def wrapper(*args, **kwargs):
        if checks_deferred() or _staged(jax.tree_util.tree_leaves((args, kwargs))):
            return compiled(checks_deferred(), False, args, kwargs)
        hit = None if stored is None else stored(args, kwargs)
        out, finite_ = hit if hit is not None else compiled(True, True, args, kwargs)
        if _staged([finite_]):  # inside the user's jax.jit, on constants only (no traced argument)
            return compiled(False, False, args, kwargs)
        if bool(finite_):
            return out
        return compiled(False, False, args, kwargs)

    wrapper.stored_programs = stored  # pyright: ignore[reportFunctionMemberAccess]  (for tests and inspection)
    return wrapper


_enable_at_import()


def committed(*arrays):
    """The arrays placed on the default device (None stays None), as a tuple.

    A jitted function compiles once per pattern of committed and uncommitted arguments (a
    solver's outputs are committed, ``jnp.zeros`` and host data are not), so a program that
    is called with both kinds costs a fresh process one compilation each; callers that feed
    one program from several places pass their arrays through this first.
    """
    import jax

    device = jax.devices()[0]
    return tuple(None if a is None else jax.device_put(a, device) for a in arrays)

