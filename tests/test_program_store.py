"""Programs traced once per machine (jaxhand.program_store): a stored program is loaded instead of
traced, gives the traced program's answer, and is kept only when its key holds everything that
shapes its trace. In-process, over a store in a dict (the compilation cache's store is tested in
test_compilation_cache.py, whose second process loads the forward kinematics untraced)."""

from __future__ import annotations

import pickle

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhand.kinematics as kinematics
from jaxhand import program_store
from jaxhand.program_store import StoredPrograms, _source_digest, _static_pickle, _storable_function, _Unstorable
from jaxhand.skeleton import default_skeleton

FUN = kinematics._forward_kinematics.__wrapped__  # jaxhand's own, module level: storable


class DictStore:
    def __init__(self):
        self.entries: dict[str, bytes] = {}

    def get(self, key):
        return self.entries.get(key)

    def put(self, key, value):
        self.entries[key] = value


def _programs(store):
    """The forward kinematics' `StoredPrograms` as a new process has it (nothing in memory), over
    `store`; its body is cacheable_jit's (the checks deferred, the finite flag)."""
    return StoredPrograms(FUN, kinematics._forward_kinematics.stored_programs.body, lambda: store)


def _untraceable(*args, **kwargs):
    raise AssertionError("traced although the program was stored")


def test_a_stored_program_loads_untraced_and_answers_the_same(monkeypatch):
    store, skel = DictStore(), default_skeleton()
    theta = np.linspace(-0.4, 0.7, 25)
    out, finite = _programs(store)((skel, theta, None), {})
    assert bool(finite) and [k.split("-")[1] for k in store.entries] == ["_forward_kinematics"]
    ref = kinematics.forward_kinematics(skel, theta)
    np.testing.assert_allclose(out.tips, ref.tips, rtol=1e-6, atol=1e-7)
    assert type(out) is type(ref) and out.transforms.shape == (20, 4, 4)

    # a new process: the kernel cannot be traced, yet the stored program answers
    ref2 = kinematics.forward_kinematics(skel, theta + 0.1)
    monkeypatch.setattr(kinematics, "_fk_kernel", _untraceable)
    again, _ = _programs(store)((skel, theta + 0.1, None), {})
    np.testing.assert_allclose(again.tips, ref2.tips, rtol=1e-6, atol=1e-7)
    with pytest.raises(AssertionError, match="traced although"):  # the patch bites when traced
        FUN(skel, jnp.asarray(theta), None)


def test_a_stored_program_compiles_with_its_compiler_options(monkeypatch):
    """`cacheable_jit(cpu_compiler_options=)`: the options reach the loaded program's compile (they
    shape no trace: the stored entry is the same), on the CPU only; with jit's own, an error."""
    from jaxhand.compilation_cache import cacheable_jit

    seen, real = [], program_store._caller
    monkeypatch.setattr(program_store, "_caller", lambda exported, name, options=None: seen.append(options) or real(exported, name, options))
    store, skel, theta = DictStore(), default_skeleton(), np.linspace(-0.4, 0.7, 25)
    body = kinematics._forward_kinematics.stored_programs.body
    options = {"xla_backend_optimization_level": 1}
    out, _ = StoredPrograms(FUN, body, lambda: store, lambda: options)((skel, theta, None), {})  # exported, then compiled
    again, _ = StoredPrograms(FUN, body, lambda: store, lambda: options)((skel, theta, None), {})  # loaded
    assert seen == [options, options] and len(store.entries) == 1
    np.testing.assert_allclose(again.tips, kinematics.forward_kinematics(skel, theta).tips, rtol=1e-6, atol=1e-7)
    # the decorator hands the options over where the default backend is the CPU
    fk = cacheable_jit(FUN, cpu_compiler_options=options)
    expect = options if jax.default_backend() == "cpu" else None
    assert fk.stored_programs.compiler_options() == expect
    with pytest.raises(ValueError, match="not both"):
        cacheable_jit(FUN, cpu_compiler_options=options, compiler_options=options)


def test_new_shapes_and_static_arguments_get_their_own_programs(monkeypatch):
    store, skel = DictStore(), default_skeleton()
    programs = _programs(store)
    programs((skel, np.zeros(25), None), {})
    programs((skel, np.zeros((3, 25)), None), {})
    programs((skel, np.zeros((3, 25)), np.eye(4)), {})
    assert len(store.entries) == 3
    programs((skel, np.ones((3, 25)), np.eye(4)), {})  # same shapes: the same program
    assert len(store.entries) == 3


def test_a_corrupt_entry_is_traced_again_and_replaced():
    store, skel = DictStore(), default_skeleton()
    _programs(store)((skel, np.zeros(25), None), {})
    (key,) = store.entries
    store.entries[key] = pickle.dumps((b"not a program", None))
    out, _ = _programs(store)((skel, np.full(25, 0.2), None), {})
    np.testing.assert_allclose(out.tips, kinematics.forward_kinematics(skel, np.full(25, 0.2)).tips, rtol=1e-6)
    assert store.entries[key] != pickle.dumps((b"not a program", None))


def test_what_is_never_stored():
    skel = default_skeleton()
    local = 1.0

    def closure(x):
        return x * local

    assert _storable_function(FUN)
    assert not _storable_function(closure)  # a closed-over value would be a constant of the program
    assert not _storable_function(lambda x: x)
    assert not _storable_function(np.sin)  # not jaxhand's: its code changes without our digest

    class Mine:  # a user's class among the static arguments
        pass

    with pytest.raises(_Unstorable, match="Mine"):
        _static_pickle((skel, Mine()))
    with pytest.raises(_Unstorable):
        _static_pickle((lambda: 0,))
    assert _static_pickle((skel, 3, "text", (1.5, None), jnp.float32))[1] == 0  # jaxhand's core, the builtins', jax's
    from jaxhand.fitting.keypoint_solver import KeypointFitConfig

    assert _static_pickle((KeypointFitConfig,))[1] == 1  # jaxhand.fitting's sources are then in the key too
    assert _source_digest(0) != _source_digest(1) != _source_digest(2)

    store = DictStore()
    programs = _programs(store)
    seen = []
    jax.jvp(lambda t: seen.append(programs((skel, t, None), {})) or t, (jnp.zeros(25),), (jnp.ones(25),))
    assert seen == [None] and store.entries == {}  # under a transformation: traced, not stored
    assert programs((skel, jnp.zeros(25), None), {}) is not None
    before = program_store.store_programs(False)
    try:
        assert programs((skel, jnp.zeros(24), None), {}) is None  # off: the caller traces
    finally:
        program_store.store_programs(before)


def test_bad_input_raises_as_when_traced():
    store, skel = DictStore(), default_skeleton()
    assert _programs(store)((skel, np.zeros(24), None), {}) is None  # the export failed: trace instead
    assert store.entries == {}
    with pytest.raises(ValueError, match="theta"):
        kinematics.forward_kinematics(skel, np.zeros(24))


def test_the_pose_editors_live_program_is_stored():
    """The editor's programs are module-level functions of the model (not closures), so a second
    start of `jaxhand gui` loads its live program instead of tracing it."""
    from jaxhand.hand import default_hand
    from jaxhand.render.gui import model

    assert all(f.stored_programs.storable for f in (model._pinned_frame, model._completed, model._posed_vertices))
    hand = default_hand()
    store = DictStore()
    programs = StoredPrograms(model._pinned_frame.__wrapped__, model._pinned_frame.stored_programs.body, lambda: store)
    mask = np.zeros(25, bool)
    mask[6] = True
    values = np.where(mask, 0.6, 0.0)
    args = (hand, hand.dynamics, hand.limits, 0.05, mask, values, np.zeros(25))
    (theta, vertices, *_), finite = programs(args, {})
    assert bool(finite) and [k.split("-")[1] for k in store.entries] == ["_pinned_frame"]
    ref = model._pinned_frame(*args)
    np.testing.assert_allclose(theta, ref[0], atol=1e-9)
    np.testing.assert_allclose(vertices, ref[1], atol=1e-6)


def test_a_new_jax_setting_in_the_same_process_gets_its_own_program():
    """Under ``jax.default_matmul_precision("highest")`` (as under any setting of the key), a
    program already used in this process is exported again with that setting, as ``jax.jit``
    traces again: the one in memory once answered, at the default precision (TF32 on a GPU)."""
    from jaxhand.hand import Hand, default_hand

    store, hand, theta = DictStore(), default_hand(), np.linspace(-0.4, 0.7, 25)
    fun = Hand._posed_vertices
    programs = StoredPrograms(fun.__wrapped__, fun.stored_programs.body, lambda: store)
    programs((hand, theta, None), {})
    with jax.default_matmul_precision("highest"):
        programs((hand, theta, None), {})
    texts = [jax.export.deserialize(bytearray(pickle.loads(blob)[0])).mlir_module() for blob in store.entries.values()]
    assert len(texts) == 2 and all("dot_general" in t for t in texts)
    assert sorted("HIGHEST" in t for t in texts) == [False, True]


def test_every_setting_jax_traces_by_is_in_the_key():
    """A program stored under JAX's default PRNG mode is not loaded by a process that sets
    ``jax_threefry_partitionable=False`` (it once was, and drew other random numbers than the
    traced program does under that setting)."""
    import jaxhand.prior as prior
    from jaxhand.compilation_cache import cacheable_jit
    from jaxhand.dynamics import handset_dynamics

    fun = prior._sample_prior.__wrapped__
    body = cacheable_jit(fun).stored_programs.body
    store, args = DictStore(), (jax.random.key(1), handset_dynamics(), 3)
    kwargs = {"temperature": None, "tau_hat": None, "limits": None}
    StoredPrograms(fun, body, lambda: store)(args, kwargs)
    with jax.threefry_partitionable(False):
        drawn, _ = StoredPrograms(fun, body, lambda: store)(args, kwargs)  # a new process, the other mode
        before = program_store.store_programs(False)
        try:
            traced = prior.sample_prior(*args)
        finally:
            program_store.store_programs(before)
    np.testing.assert_allclose(np.asarray(drawn), np.asarray(traced), rtol=1e-12)
    assert len(store.entries) == 2


def test_numpy_scalars_are_traced_not_keyed_by_value():
    """A NumPy scalar among the arguments is an array to ``filter_jit`` (traced), so one stored
    program serves every value, with each value's answer (each once exported a program of its
    own: seconds of tracing and one entry per value, for a sweep over a temperature, say)."""
    import jaxhand.prior as prior
    from jaxhand.compilation_cache import cacheable_jit
    from jaxhand.dynamics import handset_dynamics

    fun = prior._sample_prior.__wrapped__
    body = cacheable_jit(fun).stored_programs.body
    store, dyn, key = DictStore(), handset_dynamics(), jax.random.key(2)
    for t in np.linspace(0.5, 1.5, 3):
        drawn, _ = StoredPrograms(fun, body, lambda: store)((key, dyn, 3), {"temperature": t, "tau_hat": None, "limits": None})
        np.testing.assert_allclose(np.asarray(drawn), np.asarray(prior.sample_prior(key, dyn, 3, temperature=float(t))), rtol=1e-10)
    assert len(store.entries) == 1
