"""Trace once per machine: `cacheable_jit`'s store of exported programs.

JAX's compilation cache spares a new process the XLA compiler, not the tracing: a fit built on
optimistix's solvers spends seconds in Python tracing its program, in every process, before the
stored executable loads. So `jaxhand.compilation_cache.cacheable_jit` also keeps each of
jaxhand's programs as ``jax.export`` writes it (the traced and lowered StableHLO, with its input
and output types) beside the compiled programs; a later process deserialises it (milliseconds)
instead of tracing, and JAX's cache then supplies its executable.

**What is stored.** A program is kept only when everything that shapes its trace is in its key:

- the function is jaxhand's own (a module of the ``jaxhand`` package, defined at module or
  class level, without a closure: a closed-over value would be a constant of the program);
- every class and function among its non-array arguments comes from jaxhand, equinox,
  optimistix, lineax, jax, NumPy or the standard library (user code changes without a version),
  and those arguments pickle;
- the key holds the function's module and name, a digest of jaxhand's source files (of its
  layer and those below: the core, jaxhand.fitting, jaxhand.render), the
  versions of jax, jaxlib, equinox, optimistix and lineax, the JAX settings that change a trace
  (64-bit mode, default matmul precision, dtype and rank promotion, the PRNG's mode: every
  setting JAX's own trace cache is keyed by), the backend, the arrays'
  shapes, dtypes and weak types, and the pickle of the non-array arguments.

Everything else is traced as before. A process whose jaxhand modules were loaded through
jaxtyping's import hook (run-time shape checks) always traces: the checks run while tracing.
Module constants changed at run time are not seen (as by ``jax.jit`` after its first trace):
turn the store off for that (`store_programs`). Arrays spread over several devices are traced.

**Faults.** Entries go through the compilation cache's own store (atomic writes, a digest
checked on every read, one warning per process). An entry that does not load, and any error
while exporting, falls back to tracing: the function then runs, and raises, exactly as without
the store. The store is on whenever jaxhand's compilation cache is
(`jaxhand.compilation_cache.compilation_cache_dir`).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import io
import pickle
import re
import sys
import threading
import types
from collections.abc import Callable
from pathlib import Path

__all__ = ["StoredPrograms", "store_programs"]

_FORMAT = b"jaxhand-exported-1"
# Packages whose classes and functions may appear among a stored program's static arguments:
# versioned (in the key) or part of jaxhand's sources (in the digest).
_TRUSTED = frozenset({"jaxhand", "equinox", "optimistix", "lineax", "jax", "jaxlib", "numpy", "builtins", "functools",
                      "collections", "typing", "enum", "dataclasses", "operator", "math", "copyreg", "types"})
# Custom calls whose compatibility guarantee jax.export checks for: entries live in a directory
# of one jax and jaxlib version, so none is needed. Python callbacks are never allowed (a new
# process holds no such function).
_LIBRARY_CALLS = ("lapack_", "ducc_", "cusolver", "hipsolver", "cublas", "hipblas", "cu_", "hip_")
_CUSTOM_CALL = re.compile(r"custom_call @([\w.$-]+)\(")
_MAX_RETRIES = 16

_enabled = True


def store_programs(on: bool) -> bool:
    """Turn the store on or off in this process (on by default, with the compilation cache);
    off, every program is traced as by ``jax.jit`` (e.g. after changing a module constant that
    a program reads). **Returns:** the previous setting."""
    global _enabled
    before, _enabled = _enabled, bool(on)
    return before


class _Unstorable(Exception):
    """The program cannot be stored (see the module docstring); it is traced instead."""


class _Slot:
    """Where the i-th array of a program's outputs goes in the pickled output structure."""

    __slots__ = ("i",)

    def __init__(self, i: int):
        self.i = i

    def __reduce__(self):
        return (_Slot, (self.i,))


# ----------------------------------------------------------------------------------------------
# The key


# jaxhand's layers, each importing only those before it: a program of a layer runs only the
# code of that layer and the ones below (and of the classes and functions among its arguments).
_LAYERS = ("jaxhand", "jaxhand.fitting", "jaxhand.render")


def _layer(module: str) -> int:
    """Index in `_LAYERS` of the layer that holds `module` (0 for the core and anything else)."""
    return max((i for i, p in enumerate(_LAYERS) if module == p or module.startswith(p + ".")), default=0)


@functools.cache
def _source_digest(layer: int) -> bytes:
    """BLAKE2 of every .py/.pyi file of the layers up to `layer` (once per process each), so an
    edit of jaxhand.render leaves the traces of the core and of jaxhand.fitting valid."""
    folders = {}
    for package in _LAYERS:
        spec = importlib.util.find_spec(package)
        folders[package] = [Path(f).resolve() for f in ((spec.submodule_search_locations or []) if spec else [])]
    h = hashlib.blake2b(digest_size=32, person=b"jaxhand-src")
    for package in _LAYERS[: layer + 1]:
        # an installed wheel nests the upper layers inside jaxhand/: each file counts for its own layer
        others = [f for p, fs in folders.items() if p != package and p.startswith(package + ".") for f in fs]
        for root in folders[package]:
            for path in sorted(root.rglob("*.py*")):
                if path.suffix not in (".py", ".pyi") or "node_modules" in path.parts or any(path.is_relative_to(o) for o in others):
                    continue
                h.update(f"{package}/{path.relative_to(root)}".encode() + b"\0" + path.read_bytes() + b"\0")
    return h.digest()


@functools.cache
def _library_versions() -> str:
    from importlib.metadata import PackageNotFoundError, version

    out = []
    for name in ("jax", "jaxlib", "equinox", "optimistix", "lineax", "numpy"):
        try:
            out.append(f"{name}=={version(name)}")
        except PackageNotFoundError:
            out.append(f"{name}==?")
    return " ".join(out)


def _settings() -> str:
    """The JAX settings that change what a function traces to, and the backend: every setting
    JAX's own trace cache is keyed by (the PRNG's threefry_partitionable mode changes the random
    numbers a program draws, say), where JAX lists them."""
    import jax

    c = jax.config
    names = ["jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion", "jax_numpy_rank_promotion"]
    try:
        from jax._src import config as jax_config

        config_states = jax_config.config_states
        listed = jax_config.trace_context_names()  # NotImplementedError in older jaxlibs
        names += sorted(n for n in listed if n in config_states and n not in names)  # pyright: ignore[reportGeneralTypeIssues]  (typed by the fallback)
        values = [config_states[n].value if n in config_states else getattr(c, n, None) for n in names]
    except (ImportError, AttributeError, NotImplementedError):
        values = [getattr(c, n, None) for n in names]
    return " ".join(f"{n}={v}" for n, v in zip(names, values)) + f" backend={jax.default_backend()}"


def _trace_context():
    """What ``jax.jit`` keys the traces of this process by (`_settings` where JAX does not say)."""
    try:
        from jax._src.config import trace_context
    except ImportError:
        return _settings()
    return trace_context()


def _root(module: str) -> str:
    return module.partition(".")[0]


class _KeyPickler(pickle.Pickler):
    """Pickles static arguments, refusing classes and functions from untrusted packages and
    noting the highest jaxhand layer among them (`layer`)."""

    layer = 0

    def reducer_override(self, obj):
        if isinstance(obj, type | types.FunctionType | types.BuiltinFunctionType | types.MethodType | functools.partial):
            target = obj.func if isinstance(obj, functools.partial) else obj
            module = getattr(target, "__module__", None) or ""
            if _root(module) not in _TRUSTED or "<locals>" in getattr(target, "__qualname__", "<locals>"):
                raise _Unstorable(f"{getattr(target, '__qualname__', target)!r} of {module or 'no module'}")
        else:
            module = type(obj).__module__
            if _root(module) not in _TRUSTED:
                raise _Unstorable(f"an argument of type {type(obj).__qualname__} ({module})")
        if _root(module) == "jaxhand":
            self.layer = max(self.layer, _layer(module))
        return NotImplemented


def _static_pickle(structure) -> tuple[bytes, int]:
    """The pickle of `structure` and the highest jaxhand layer of its classes and functions."""
    buf = io.BytesIO()
    pickler = _KeyPickler(buf, protocol=5)
    try:
        pickler.dump(structure)
    except _Unstorable:
        raise
    except Exception as e:  # anything that does not pickle
        raise _Unstorable(f"the arguments do not pickle ({type(e).__name__})") from e
    return buf.getvalue(), pickler.layer


def _storable_function(fun) -> bool:
    module = getattr(fun, "__module__", None) or ""
    qualname = getattr(fun, "__qualname__", "")
    if _root(module) != "jaxhand" or "<locals>" in qualname or "<lambda>" in qualname:
        return False
    if getattr(fun, "__closure__", None):
        return False
    loader = getattr(getattr(sys.modules.get(module), "__spec__", None), "loader", None)
    return not type(loader).__module__.startswith("jaxtyping")  # run-time shape checks: always trace


# ----------------------------------------------------------------------------------------------
# Export and call


def _export(flat, avals):
    """``jax.export`` of ``flat``, allowing the library custom calls it finds."""
    import jax

    allowed: set[str] = set()
    jitted = jax.jit(flat)
    for _ in range(_MAX_RETRIES):
        checks = [jax.export.DisabledSafetyCheck.custom_call(t) for t in sorted(allowed)]
        try:
            return jax.export.export(jitted, disabled_checks=checks)(*avals)
        except ValueError as e:
            found = set(_CUSTOM_CALL.findall(str(e))) - allowed
            if "custom calls" not in str(e) or not found:
                raise
            if not all(t.startswith(_LIBRARY_CALLS) for t in found):
                raise _Unstorable(f"custom calls {sorted(found)}") from e
            allowed |= found
    raise _Unstorable("too many custom calls")


def _caller(exported, name: str, compiler_options: dict | None = None):
    """A jitted call of a deserialised program, named after the function (JAX's logs and cache),
    compiled with `compiler_options` (XLA's; the trace does not depend on them)."""
    import jax

    def call(*leaves):
        return exported.call(*leaves)

    call.__name__ = call.__qualname__ = name
    return jax.jit(call, compiler_options=compiler_options) if compiler_options else jax.jit(call)


class StoredPrograms:
    """The stored programs of one `cacheable_jit` function.

    ``StoredPrograms(fun, body, store, compiler_options=None)``: ``body(args, kwargs)`` traces
    the function (with the checks deferred, returning ``(outputs, all_finite)``); ``store()``
    gives the compilation cache's store (``get(key)``, ``put(key, bytes)``) or None when the
    cache is off; ``compiler_options()`` gives the XLA options a loaded program compiles with
    (asked at each new program: they may depend on the backend; JAX's compilation cache keys
    its executables by them). Calling
    the instance with concrete arguments returns ``body``'s result through a stored (or newly
    stored) program, or None when this call cannot use the store (then trace as usual).
    """

    def __init__(self, fun: Callable, body: Callable, store: Callable, compiler_options: Callable | None = None):
        self.fun = fun
        self.body = body
        self.store = store
        self.compiler_options = compiler_options or (lambda: None)
        self.name = re.sub(r"\W", "_", getattr(fun, "__name__", "program"))
        self.storable = _storable_function(fun)
        self._programs: dict = {}  # in-process: (structure, statics, avals) -> (caller, skeleton) or None
        self._lock = threading.Lock()

    def __call__(self, args, kwargs):
        if not (_enabled and self.storable):
            return None
        import jax

        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return None  # under jvp, grad or vmap with concrete values: a stored program has no derivative
        arrays = [i for i, x in enumerate(leaves) if _is_array(x)]
        shardings = tuple(getattr(leaves[i], "sharding", None) for i in arrays)
        if any(s is not None and len(s.device_set) > 1 for s in shardings):
            return None  # spread over devices: the stored programs are single-device programs
        try:
            avals = tuple(jax.typeof(leaves[i]) for i in arrays)
            taken = set(arrays)
            # the settings too: under a new one (jax.default_matmul_precision(...), say) jax.jit traces again
            memo = (treedef, tuple(x for i, x in enumerate(leaves) if i not in taken), avals, shardings, _trace_context())
            hash(memo)
        except TypeError:
            return None  # unhashable static arguments: filter_jit would refuse them too
        entry = self._programs.get(memo, False)
        first = entry is False
        if first:
            store = self.store()
            if store is None:
                return None
            with self._lock:
                entry = self._programs.get(memo, False)
                if entry is False:
                    entry = self._programs[memo] = self._load_or_export(store, leaves, treedef, arrays, avals)
        if entry is None:
            return None
        caller, skeleton = entry
        try:
            *values, finite = caller(*[leaves[i] for i in arrays])
        except Exception:
            if not first:
                raise
            self._programs[memo] = None  # a program that does not run here: trace instead
            return None
        return _fill(skeleton, values), finite

    def _load_or_export(self, store, leaves, treedef, arrays, avals):
        import jax

        try:
            taken = set(arrays)
            static = jax.tree_util.tree_unflatten(treedef, [_Slot(i) if i in taken else x for i, x in enumerate(leaves)])
            statics, layer = _static_pickle(static)
            h = hashlib.blake2b(digest_size=20, person=b"jaxhand-trace")
            for part in (_FORMAT, f"{self.fun.__module__}:{self.fun.__qualname__}".encode(),
                         _source_digest(max(layer, _layer(self.fun.__module__))),
                         _library_versions().encode(), _settings().encode(), repr(avals).encode(), statics):
                h.update(len(part).to_bytes(8, "little"))
                h.update(part)
        except _Unstorable:
            return None
        key = f"exported-{self.name[:48]}-{h.hexdigest()}"
        blob = store.get(key)
        if blob is not None:
            try:
                exported_bytes, skeleton = pickle.loads(blob)
                exported = jax.export.deserialize(bytearray(exported_bytes))
                return _caller(exported, self.name, self.compiler_options()), skeleton
            except Exception:
                pass  # an entry of another format: export again (and replace it)
        try:
            exported_bytes, skeleton = self._export(treedef, leaves, arrays, avals)
            exported = jax.export.deserialize(exported_bytes)  # the form later processes load
        except Exception:
            return None  # traced as usual (a bad input raises there, as without the store)
        try:
            store.put(key, pickle.dumps((bytes(exported_bytes), skeleton), protocol=5))
        except Exception:
            pass  # unpicklable outputs: not stored, still used in this process
        return _caller(exported, self.name, self.compiler_options()), skeleton

    def _export(self, treedef, leaves, arrays, avals):
        import jax

        out_skeleton = []

        def flat(*values):
            full = list(leaves)
            for i, v in zip(arrays, values):
                full[i] = v
            args, kwargs = jax.tree_util.tree_unflatten(treedef, full)
            out, finite = self.body(args, kwargs)
            out_leaves, out_def = jax.tree_util.tree_flatten(out)
            place = {i: k for k, i in enumerate(i for i, x in enumerate(out_leaves) if _is_array(x))}
            out_skeleton.append(jax.tree_util.tree_unflatten(out_def, [_Slot(place[i]) if i in place else x for i, x in enumerate(out_leaves)]))
            return [x for i, x in enumerate(out_leaves) if i in place] + [finite]

        specs = [jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type) for a in avals]
        exported = _export(flat, specs)
        return exported.serialize(), out_skeleton[-1]


def _is_array(x) -> bool:
    import jax
    import numpy as np

    # filter_jit's rule (equinox.is_array): NumPy scalars are traced too, not one program per value
    return isinstance(x, jax.Array | np.ndarray | np.generic)


def _fill(skeleton, values):
    import jax

    return jax.tree_util.tree_map(lambda x: values[x.i] if isinstance(x, _Slot) else x, skeleton,
                                  is_leaf=lambda x: isinstance(x, _Slot))
