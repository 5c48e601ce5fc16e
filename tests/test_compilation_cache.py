"""The persistent compilation cache (jaxhand.compilation_cache): where it lives, what it stores,
and every fault the issue names, each in fresh subprocesses with their own HOME and
XDG_CACHE_HOME (a corrupt or truncated entry, a read-only home, a read-only cache, a full disk,
two processes writing the same entries at once, entries of another jax version). Each fault: the
program still gives the right answer, with at most one warning.

`cacheable_jit` (programs without host callbacks, checks still raising) is tested in-process.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
import pytest

import jaxhand
from jaxhand._checks import check_positive
from jaxhand.compilation_cache import CompilationCacheWarning, cacheable_jit, checks_deferred, deferred_checks, on_device
from jaxhand.kinematics import forward_kinematics
from jaxhand.skeleton import default_skeleton

VERSIONED = f"xla-{jax.__version__}-{jaxlib.__version__}-jaxhand-{jaxhand.__version__}"

# A fresh process: import jaxhand (which turns the cache on), run one jaxhand program (the
# forward kinematics, a checked `cacheable_jit` program) and report the cache's events.
WORKER = r"""
import json, sys, warnings
warnings.simplefilter("always")
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    if len(sys.argv) > 1 and sys.argv[1] not in ("import-only", "untraced"):  # pretend another jax version
        import jax
        jax.__version__ = sys.argv[1]
    import jax
    events = {"hits": 0, "writes": 0}
    def on_event(name, **kw):
        if name == "/jax/compilation_cache/cache_hits":
            events["hits"] += 1
        elif name == "/jax/compilation_cache/cache_misses":
            events["writes"] += 1
    jax.monitoring.register_event_listener(on_event)
    import numpy as np
    import jaxhand
    from jaxhand.kinematics import forward_kinematics
    from jaxhand.skeleton import default_skeleton
    if "untraced" in sys.argv:  # the kinematics cannot be traced: only a stored program answers
        import jaxhand.kinematics
        def untraceable(*args):
            raise RuntimeError("traced")
        jaxhand.kinematics._fk_kernel = untraceable
    theta = np.linspace(-0.3, 0.6, 25).astype(np.float32)
    tips = None if "import-only" in sys.argv else np.asarray(forward_kinematics(default_skeleton(), theta).tips).tolist()
d = jaxhand.compilation_cache.compilation_cache_dir()
print(json.dumps({
    "dir": None if d is None else str(d),
    "jax_dir": jax.config.jax_compilation_cache_dir,
    "tips": tips,
    **events,
    "warnings": [f"{w.category.__name__}: {w.message}" for w in caught if "cache" in str(w.message).lower()],
}))
"""


def _env(home: Path, **extra) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "JAXHAND_COMPILATION_CACHE"))}
    env.update(HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"), JAX_PLATFORMS="cpu", **extra)
    env.pop("XLA_FLAGS", None)
    return env


@pytest.fixture(autouse=True)
def _same_cache_after():
    """Every test leaves this process's cache as it found it (the later test files of the same
    worker load their programs from it: a test that left JAX's own file cache on jaxhand's folder
    once made them all compile again)."""
    from jaxhand import compilation_cache as cc

    before = cc.compilation_cache_dir(), jax.config.jax_compilation_cache_dir
    yield
    assert (cc.compilation_cache_dir(), jax.config.jax_compilation_cache_dir) == before, "the test moved the cache"


def _run(home: Path, *args, prefix=(), background=False, cwd=None, **extra):
    cmd = [*prefix, sys.executable, "-c", WORKER, *args]
    if background:
        return subprocess.Popen(cmd, env=_env(home, **extra), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = subprocess.run(cmd, env=_env(home, **extra), capture_output=True, text=True, timeout=300, cwd=cwd)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _entries(directory: Path) -> list[Path]:
    return sorted(p for p in directory.glob("*.jaxhand-xla"))


@pytest.fixture(scope="module")
def populated(tmp_path_factory):
    """A home whose cache holds the worker's programs, a copy of them, and the worker's answer.

    JAX's cache keys depend on the cache's path (an XLA option names it), so tests reuse this
    home and restore its entries (`_restore`) instead of copying the cache elsewhere.
    """
    home = tmp_path_factory.mktemp("home")
    first = _run(home)
    stash = tmp_path_factory.mktemp("stash") / "entries"
    shutil.copytree(home / ".cache" / "jaxhand" / VERSIONED, stash)
    return home, first, stash


def _restore(populated) -> tuple[Path, Path]:
    """The populated home with its entries as the first process wrote them."""
    home, _, stash = populated
    directory = home / ".cache" / "jaxhand" / VERSIONED
    for other in (home / ".cache" / "jaxhand").iterdir():
        shutil.rmtree(other)
    shutil.copytree(stash, directory)
    return home, directory


# ------------------------------------------------------------------------------------------
# Where it lives, what it stores, who decides


def test_first_process_writes_second_loads(populated):
    _, first, _ = populated
    home, directory = _restore(populated)
    assert first["dir"] == str(directory) == first["jax_dir"]
    assert first["writes"] > 0 and first["warnings"] == []
    assert _entries(directory), "the jaxhand program was not stored (a host callback in it?)"
    second = _run(home, "untraced")  # loads its programs untraced (jaxhand.program_store)
    assert second["hits"] >= 1 and second["writes"] == 0 and second["warnings"] == []
    assert second["tips"] == first["tips"]
    assert any(p.name.startswith("exported-_forward_kinematics-") for p in _entries(directory))


def test_environment_variable_and_user_config(tmp_path):
    off = _run(tmp_path, "import-only", JAXHAND_COMPILATION_CACHE="off")
    assert off["dir"] is None and off["jax_dir"] is None
    moved = _run(tmp_path, "import-only", JAXHAND_COMPILATION_CACHE=str(tmp_path / "elsewhere"))
    assert moved["dir"] == moved["jax_dir"] == str(tmp_path / "elsewhere" / VERSIONED)
    users = _run(tmp_path, "import-only", JAX_COMPILATION_CACHE_DIR=str(tmp_path / "users"))
    assert users["dir"] is None and users["jax_dir"] == str(tmp_path / "users")  # left alone


def test_environment_variable_on_and_relative_paths(tmp_path):
    """``JAXHAND_COMPILATION_CACHE=1`` (or ``on``) keeps the default directory, and a relative
    path is made absolute: both were taken as relative paths (a folder ``1`` in the working
    directory, one a later ``os.chdir`` left behind)."""
    work = tmp_path / "work"
    work.mkdir()
    default = str(tmp_path / ".cache" / "jaxhand" / VERSIONED)
    for on in ("1", "on", "True"):
        got = _run(tmp_path, "import-only", cwd=work, JAXHAND_COMPILATION_CACHE=on)
        assert got["dir"] == got["jax_dir"] == default, on
    relative = _run(tmp_path, "import-only", cwd=work, JAXHAND_COMPILATION_CACHE="rel")
    assert relative["dir"] == relative["jax_dir"] == str(work / "rel" / VERSIONED)
    assert not any(p.name in ("1", "on", "True") for p in work.iterdir())


def test_enable_and_disable_in_process(tmp_path):
    from jaxhand import compilation_cache as cc

    before = cc.compilation_cache_dir()
    try:
        directory = cc.enable_compilation_cache(tmp_path / "c")
        assert directory == tmp_path / "c" / VERSIONED and cc.compilation_cache_dir() == directory
        assert jax.config.jax_compilation_cache_dir == str(directory)
        cc.disable_compilation_cache()
        assert cc.compilation_cache_dir() is None and jax.config.jax_compilation_cache_dir is None
    finally:
        # back to the store this process had (jaxhand's, not JAX's own file cache on the same
        # folder: the later test files of this worker load their programs from it)
        cc.disable_compilation_cache()
        if before is not None:
            assert cc.enable_compilation_cache(before.parent) == before


# ------------------------------------------------------------------------------------------
# Faults: the right answer, at most one warning


def _assert_recovers(result, first, *, warned: bool):
    assert result["tips"] == first["tips"], "a wrong program was loaded"
    assert len(result["warnings"]) == (1 if warned else 0), result["warnings"]
    if warned:
        assert result["warnings"][0].startswith("CompilationCacheWarning")


def test_corrupt_and_truncated_entries(populated):
    first = populated[1]
    home, directory = _restore(populated)
    entries = _entries(directory)
    assert len(entries) >= 2
    data = entries[0].read_bytes()
    entries[0].write_bytes(data[: len(data) // 2])  # truncated
    data = bytearray(entries[1].read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte flipped
    entries[1].write_bytes(bytes(data))
    result = _run(home)
    _assert_recovers(result, first, warned=True)
    again = _run(home)  # the bad entries were replaced by good ones
    _assert_recovers(again, first, warned=False)
    assert again["writes"] == 0


def test_another_jax_version_has_its_own_directory(populated):
    first = populated[1]
    home, directory = _restore(populated)
    other = directory.parent / directory.name.replace(f"xla-{jax.__version__}-", "xla-0.0.1-")
    result = _run(home, "0.0.1")  # its own directory: nothing of ours is even looked at
    assert result["dir"] == str(other) and result["hits"] == 0
    _assert_recovers(result, first, warned=False)


def test_entries_are_bound_to_key_and_versions(tmp_path, monkeypatch):
    """An entry read back under another key or by other versions is refused, never loaded."""
    from jaxhand import compilation_cache as cc
    from jaxhand.compilation_cache import _VerifiedFileCache

    monkeypatch.setattr(cc, "_warned", False)

    ours = _VerifiedFileCache(tmp_path, b"jax 0.10.2 jaxlib 0.10.2 jaxhand 0.1.0")
    ours.put("jit_f-1234", b"program bytes")
    assert ours.get("jit_f-1234") == b"program bytes"
    (tmp_path / "jit_g-5678.jaxhand-xla").write_bytes((tmp_path / "jit_f-1234.jaxhand-xla").read_bytes())
    with pytest.warns(CompilationCacheWarning, match="truncated, corrupt or from other versions"):
        assert ours.get("jit_g-5678") is None  # same bytes, another key
    assert not (tmp_path / "jit_g-5678.jaxhand-xla").exists()  # and deleted
    theirs = _VerifiedFileCache(tmp_path, b"jax 0.10.3 jaxlib 0.10.3 jaxhand 0.1.0")
    assert theirs.get("jit_f-1234") is None  # other versions (warned once per process already)
    assert ours.get("jit_f-1234") is None  # it was deleted as unusable
    with pytest.raises(ValueError, match="unexpected cache key"):
        ours.get("../escape")


def test_two_processes_write_the_same_entries_at_once(populated, tmp_path):
    first = populated[1]
    procs = [_run(tmp_path, background=True) for _ in range(2)]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-3000:]
        results.append(json.loads(out.strip().splitlines()[-1]))
    for r in results:
        _assert_recovers(r, first, warned=False)
    directory = tmp_path / ".cache" / "jaxhand" / VERSIONED
    assert not list(directory.glob(".tmp-*")), "a temporary file was left behind"
    third = _run(tmp_path)
    _assert_recovers(third, first, warned=False)
    assert third["hits"] >= 1 and third["writes"] == 0


def _unshare() -> list[str]:
    """A private mount namespace (unprivileged user namespaces) for a tmpfs of our own."""
    tool = shutil.which("unshare")
    if tool is None or subprocess.run([tool, "-rm", "true"], capture_output=True).returncode != 0:
        pytest.skip("needs unshare -rm (user and mount namespaces) to mount a tmpfs")
    return [tool, "-rm", "sh", "-c", '"$0" "$@"']


def _in_tmpfs(mount: Path, options: str, setup: str = ""):
    """A command prefix: mount a tmpfs with `options` at `mount`, run `setup`, then the worker."""
    prefix = _unshare()
    script = f'mount -t tmpfs -o {options} tmpfs "{mount}" && {setup or "true"} && exec "$0" "$@"'
    return [prefix[0], "-rm", "sh", "-c", script]


def test_read_only_home(populated, tmp_path):
    first = populated[1]
    home = tmp_path / "home"
    home.mkdir()
    result = _run(home, prefix=_in_tmpfs(home, "ro,size=1m"))
    assert result["dir"] is None
    _assert_recovers(result, first, warned=True)


def test_read_only_cache_is_read(populated):
    first, stash = populated[1], populated[2]
    home, directory = _restore(populated)
    setup = f'cp -a "{stash}/." "{directory}/" && mount -o remount,ro "{directory}"'
    result = _run(home, prefix=_in_tmpfs(directory, "size=64m", setup))
    assert result["hits"] >= 1
    _assert_recovers(result, first, warned=True)


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0, reason="root writes to read-only directories")
def test_read_only_cache_by_chmod(populated):
    first = populated[1]
    home, directory = _restore(populated)
    for entry in _entries(directory):
        entry.unlink()
    directory.chmod(0o555)
    try:
        result = _run(home)
    finally:
        directory.chmod(0o755)
    _assert_recovers(result, first, warned=True)


def test_full_disk(populated, tmp_path):
    first = populated[1]
    home = tmp_path / "home"
    home.mkdir()
    result = _run(home, prefix=_in_tmpfs(home, "size=8k"))  # room for the directories, not for an entry
    _assert_recovers(result, first, warned=True)
    directory = home / ".cache" / "jaxhand" / VERSIONED
    assert not directory.exists() or not any(directory.iterdir()), "half-written files were left behind"


# ------------------------------------------------------------------------------------------
# cacheable_jit: no host callback in the stored program, the checks still raise


def test_cacheable_jit_raises_like_jit_and_differentiates():
    skel = default_skeleton()
    theta = jnp.linspace(-0.3, 0.6, 25)
    with pytest.raises(Exception, match="theta contains NaN or inf"):
        forward_kinematics(skel, theta.at[3].set(jnp.nan))  # eager: the deferred program, then the checked one
    with pytest.raises(Exception, match="theta contains NaN or inf"):
        jax.jit(forward_kinematics)(skel, theta.at[3].set(jnp.nan))  # after the deferred trace of the same shapes

    @cacheable_jit
    def f(x):
        return jnp.sum(jnp.sin(check_positive("x", x)) ** 2)

    x = jnp.asarray([0.3, 1.2])
    np.testing.assert_allclose(np.asarray(jax.grad(f)(x)), np.asarray(jnp.sin(2 * x)), rtol=1e-12)  # eager grad
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(f))(x)), np.asarray(jnp.sin(2 * x)), rtol=1e-12)
    with pytest.raises(Exception, match="x must be positive"):
        jax.grad(f)(-x)


def test_cacheable_jit_under_the_users_jit_on_constants_only():
    """Inside the user's ``jax.jit``, a jaxhand function whose arguments are all constants (NumPy
    data closed over, no tracer among them) is traced into that program with its checks raising
    (it once took the eager path and failed with a TracerBoolConversionError on its NaN flag)."""
    skel = default_skeleton()
    theta = np.linspace(-0.3, 0.6, 25)

    @jax.jit
    def shifted(x):
        return x + forward_kinematics(skel, theta).tips

    np.testing.assert_allclose(np.asarray(shifted(1.0)), 1.0 + np.asarray(forward_kinematics(skel, theta).tips), rtol=1e-12)
    bad = theta.copy()
    bad[3] = np.nan
    with pytest.raises(Exception, match="theta contains NaN or inf"):
        jax.block_until_ready(jax.jit(lambda x: x + forward_kinematics(skel, bad).tips)(1.0))


@jax.jit
def _doubled_checked(x):
    return 2.0 * check_positive("x", x)


def _scan_checked(carry, x):
    return carry, check_positive("x", x)


def test_cacheable_jit_checks_inside_a_cached_trace_still_raise():
    """A check inside a function JAX caches the trace of (a ``jax.jit`` of its own, a loop's
    body, optimistix's jitted solvers) raises from the checked re-run, and under the user's
    ``jax.jit`` after it: the re-run once reused the trace made with the checks deferred and
    returned the NaN."""

    @cacheable_jit
    def by_jit(x):
        return _doubled_checked(x)

    @cacheable_jit
    def by_scan(x):
        return jax.lax.scan(_scan_checked, 0.0, x)[1]

    for f in (by_jit, by_scan):
        assert np.all(np.isfinite(np.asarray(f(jnp.ones(3)))))
        with pytest.raises(Exception, match="x must be positive"):
            f(-jnp.ones(3))
        with pytest.raises(Exception, match="x must be positive"):
            jax.block_until_ready(jax.jit(f)(-jnp.ones(3)))


def test_cacheable_jit_program_holds_no_host_callback():
    seen = []

    @cacheable_jit
    def f(x):
        seen.append(checks_deferred())
        return check_positive("x", x) * 2.0

    assert float(f(jnp.asarray(3.0))) == 6.0
    assert seen == [True]  # traced once, deferred
    text = jax.jit(lambda x: f(x)).lower(jnp.asarray(3.0)).as_text()
    assert "callback" in text  # under the user's jit the check is a host callback...
    with pytest.raises(Exception, match="x must be positive"):
        f(jnp.asarray(-1.0))  # ...and eagerly it still raises, from the re-run
    assert seen[0] is True and seen[1:] and not any(seen[1:])  # checked traces only after the first


def test_finite_selects_what_must_be_finite():
    """An answer that may hold inf (here: a standard error) runs once; a failed check, which
    turns the selected part into NaN, still raises from the checked re-run."""
    seen = []

    @cacheable_jit(finite=lambda out: out[0])
    def f(x):
        seen.append(checks_deferred())
        x = check_positive("x", x)
        return 2.0 * x, jnp.where(x > 1.0, jnp.inf, 1.0)

    value, se = f(jnp.asarray(3.0))
    assert float(value) == 6.0 and float(se) == np.inf and seen == [True]  # no re-run over the inf
    with pytest.raises(Exception, match="x must be positive"):
        f(jnp.asarray(-1.0))
    assert seen == [True, False]


def test_fitting_webxr_and_prior_programs_are_stored(caplog):
    """The programs of fit_dynamics, the WebXR import, the marker-free prior and the prior's
    functions hold no host callback, so the persistent cache stores them (they once held
    jaxhand's raising checks, and every process compiled them again). JAX logs each program it
    cannot store; shapes no other test of this file uses, so each is compiled (or loaded) here."""
    import jaxhand as jh
    from jaxhand.fitting.fit import fit_dynamics
    from jaxhand.fitting.posture_data import PostureData
    from jaxhand.fitting.synthetic import sample_postures

    dyn = jh.handset_dynamics()
    tau, theta, _ = sample_postures(dyn, 7, jax.random.key(0))
    matrices = jh.to_webxr_joints(jh.default_skeleton(), np.full((3, 25), 0.2), np.broadcast_to(np.eye(4), (3, 4, 4)))
    with caplog.at_level(logging.DEBUG, logger="jax._src.compiler"):
        fit_dynamics(dyn, PostureData(tau, theta), max_steps=3)
        jh.from_webxr_joints(matrices)
        jh.log_prior(dyn, jnp.zeros((3, 25)))
        jh.sample_prior(jax.random.key(1), dyn, 3)
    unstored = [r.getMessage() for r in caplog.records if "because it uses host callbacks" in r.getMessage()]
    assert not unstored, unstored


def test_warning_category_is_exported():
    assert issubclass(CompilationCacheWarning, UserWarning)


LAZY = r"""
import json, sys
import jaxhand
before = {"jax": "jax" in sys.modules, "cache_module": "jaxhand.compilation_cache" in sys.modules}
from jaxhand.camera import Camera  # the first of jaxhand's JAX modules
import jax
print(json.dumps({**before, "jax_dir": jax.config.jax_compilation_cache_dir}))
"""


def test_lazy_package_turns_the_cache_on_with_its_first_jax_module(tmp_path):
    """``import jaxhand`` imports no JAX and leaves JAX's settings alone; the first module that
    computes (here `jaxhand.camera`) turns the cache on."""
    out = subprocess.run([sys.executable, "-c", LAZY], env=_env(tmp_path), capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["jax"] is False and got["cache_module"] is False
    assert got["jax_dir"] == str(tmp_path / ".cache" / "jaxhand" / VERSIONED)


def test_deferred_checks_keep_a_program_of_ones_own_free_of_host_callbacks():
    """`deferred_checks()`: jaxhand's checks traced inside it give NaN instead of a host callback
    (which keeps JAX from storing a program), and only inside it; outside, they raise."""
    def program(x, deferred):
        if deferred:
            with deferred_checks():
                assert checks_deferred()
                return check_positive("x", x)
        return check_positive("x", x)

    assert not checks_deferred()
    deferred = jax.jit(lambda x: program(x, True))
    assert "callback" not in deferred.lower(jnp.ones(3)).as_text()
    assert "callback" in jax.jit(lambda x: program(x, False)).lower(jnp.ones(3)).as_text()  # control
    np.testing.assert_array_equal(np.asarray(deferred(jnp.ones(3))), 1.0)
    assert np.all(np.isnan(np.asarray(deferred(-jnp.ones(3)))))
    with pytest.raises(Exception, match="x must be positive"):
        jax.block_until_ready(jax.jit(lambda x: program(x, False))(-jnp.ones(3)))
    assert not checks_deferred()


def test_on_device_compiles_nothing_for_host_data(caplog):
    """`on_device` copies host data without an eager conversion program (a fresh process would
    wait for one per new shape); the control shows `jnp.asarray` compiling one for the same data."""
    def compiles(fn, shape):
        caplog.clear()
        with jax.log_compiles(True), caplog.at_level(logging.WARNING):
            out = jax.block_until_ready(fn(np.full(shape, 1.5)))
        return out, [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling")]

    out, logged = compiles(lambda x: on_device(x, jnp.float32), (7, 13, 3))
    assert logged == [] and isinstance(out, jax.Array) and out.dtype == jnp.float32 and float(out[0, 0, 0]) == 1.5
    _, logged = compiles(lambda x: jnp.asarray(x, jnp.float32), (7, 13, 5))
    assert logged, "control: an eager jnp.asarray of a new shape compiles"
    traced = jax.jit(lambda t: on_device(t, jnp.float32) * 2)(np.ones(3))  # tracers pass through jnp.asarray
    np.testing.assert_array_equal(np.asarray(traced), 2.0)


def test_the_store_keeps_within_its_size_bound_least_recently_used_first(tmp_path):
    import time

    from jaxhand.compilation_cache import _VerifiedFileCache

    store = _VerifiedFileCache(tmp_path, b"tag", max_bytes=10_000)
    blob = b"x" * 1_900  # about 1,950 bytes on disk: five entries fit, six do not
    for i in range(5):
        store.put(f"k{i}", blob)
        os.utime(tmp_path / f"k{i}.jaxhand-xla", (1e9 + i, 1e9 + i))  # written in this order
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"k{i}.jaxhand-xla" for i in range(5)]
    assert store.get("k0") == blob  # k0 used now: k1 is the least recently used
    assert (tmp_path / "k0.jaxhand-xla").stat().st_mtime > time.time() - 60
    store.put("k5", blob)  # past the bound: down to three quarters of it
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["k0.jaxhand-xla", "k4.jaxhand-xla", "k5.jaxhand-xla"], left
    assert sum(p.stat().st_size for p in tmp_path.iterdir()) <= 7_500
    assert store.get("k1") is None and store.get("k5") == blob
    unbounded = _VerifiedFileCache(tmp_path, b"tag")
    for i in range(6, 12):
        unbounded.put(f"k{i}", blob)
    assert len(list(tmp_path.iterdir())) == 9


def test_rewriting_an_entry_evicts_nothing_while_the_store_is_within_its_bound(tmp_path):
    """The running count added a replaced entry's bytes again: four entries rewritten twice
    each were counted as twelve and evicted down to three quarters, though four fit."""
    from jaxhand.compilation_cache import _VerifiedFileCache

    store = _VerifiedFileCache(tmp_path, b"tag", max_bytes=10_000)
    blob = b"x" * 1_900
    for _ in range(3):
        for i in range(4):
            store.put(f"k{i}", blob)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"k{i}.jaxhand-xla" for i in range(4)]


def test_enable_compilation_cache_checks_its_bound(tmp_path):
    from jaxhand import compilation_cache as cc

    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="max_bytes: expected a positive number of bytes or None"):
            cc.enable_compilation_cache(tmp_path, max_bytes=bad)
