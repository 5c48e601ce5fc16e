"""Time to first result in a fresh process, with the persistent compilation cache empty and warm
(issue 15).

Every row runs in its own fresh Python process (``subprocess``), the way a user starts a script.
Each case runs twice: first with an empty cache directory (``JAXHAND_COMPILATION_CACHE`` pointed
at a new temporary folder: the first run ever on a machine), then a second process on the same
folder (every later run). Times inside a process are measured from the process's first line:

- ``import_s``: ``import jax`` and the modules the case needs; ``setup_s``: the default hand,
  cameras and observations (small jaxhand programs, compiled or loaded from the cache);
- ``first_call_s``: the case's first call (compile, or load, plus run), blocked on its result;
- ``warm_call_s``: the same call again in the same process (run only); ``ready_s``: process
  start to the first result; ``process_s``: the whole subprocess, Python's start included.

For ``keypoints``, ``pose`` and ``editor`` a third process on the warm folder runs with
`jaxhand.program_store` off (``--traced``): every program traced again, its compiled form still
loaded from the cache (the baseline of the stored traces; a first such process fills the
cache with the compiled forms of the traced programs, the second is timed).

Cases:

- ``keypoints``: `fit_pose` of one frame from 21 2-D landmarks (``joints21``) in one 256 px view,
  the root estimated; the error against the true posture.
- ``pose``: `Hand.pose` of the default hand, and the gradient of a scalar of its vertices.
- ``editor``: the pose editor's `EditorModel` built (its live solver compiled) and its first
  pinned solve (the first frame the page can show).
- ``silhouettes``: `fit_pose` from 3 views at 128x128 (``parametrisation="inputs"``, the ``auto``
  schedule, 15 steps a stage, as ``benchmarks/pose_fit.py``) of a natural posture, masks rendered
  with the moderngl `Renderer` (not with `soft_silhouette`); first call, then a second posture
  (same shapes); steps, time per step, mean angle [deg] and vertex [mm] errors. Baseline row:
  the same with the stages' Jacobian by JAX's forward mode through `soft_silhouette` on the
  full mesh (what `fit_pose` did before `jaxhand.fitting.silhouette_solver`).
- ``batched``: `fit_pose` over 1,024 frames of 21 landmarks at once, root estimated: frames/s
  (best of 3), against the same solver under XLA's default CPU options (YNNPACK fusions and
  MLIR fusion emitters on; `jaxhand.fitting.pose_keypoints.BATCH_COMPILER_OPTIONS` turns both off), both timed alternately in
  one process (best of 4 each), the single-frame `fit_pose` called frame by frame (the naive loop) and
  MediaPipe's own detection time per frame (`jaxhand.fitting.detect_landmarks`) where
  ``mediapipe`` imports (the ``detect`` extra).
- ``cli``: ``jaxhand --help`` and each subcommand's ``--help`` (a fresh process each).
- ``silhouette_options``: the silhouette fit with each of `SILHOUETTE_OPTIONS` (prior weight,
  steps a stage, schedule, the stages' early stop) in one process: warm time, steps (per stage
  too), time per step and errors.

Run: ``python benchmarks/time_to_result.py [--quick] [--cases keypoints,batched]`` (writes
benchmarks/results/time_to_result.json and .md). ``--quick``: 64 px silhouettes, 4 steps a
stage, 256 frames. ``--cases``: only those cases (``cli`` for the command-line rows;
``silhouettes`` includes its autodiff baseline; ``silhouette_options``), their rows merged into
the results file.
"""

from __future__ import annotations

import time

_T0 = time.perf_counter()

import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

HERE = Path(__file__).resolve().parent
QUICK = "--quick" in sys.argv
# ``--cases keypoints,batched``: run only those cases (and the command-line rows only if "cli"
# is named) and merge their rows into the results file
CASES = sys.argv[sys.argv.index("--cases") + 1].split(",") if "--cases" in sys.argv else None
N_BATCH = 256 if QUICK else 1024


def _since_start() -> float:
    return time.perf_counter() - _T0


# ------------------------------------------------------------------------------------------
# Workers (one fresh process each)


def _cache_events():
    import jax

    events = {"cache_hits": 0, "cache_misses": 0}

    def on_event(name, **kw):
        if name == "/jax/compilation_cache/cache_hits":
            events["cache_hits"] += 1
        elif name == "/jax/compilation_cache/cache_misses":
            events["cache_misses"] += 1

    jax.monitoring.register_event_listener(on_event)
    return events


def _random_posture(hand, seed):
    """A natural posture under sparse inputs (`_common.sparse_flexion_inputs`, as
    benchmarks/pose_fit.py), float32."""
    import jax.numpy as jnp
    import numpy as np

    sys.path.insert(0, str(HERE))
    from _common import sparse_flexion_inputs

    return np.asarray(hand.natural(jnp.asarray(sparse_flexion_inputs(seed), jnp.float32)))


def _keypoint_frames(hand, cam, thetas):
    """(B, 21, 2) projected joints21 landmarks of postures (B, 25) at the identity root."""
    import numpy as np

    import jaxhand as jh
    from jaxhand.fitting.landmark_detection import MP_TO_WEBXR

    kp = np.asarray(hand.kinematics(thetas).keypoints)[..., MP_TO_WEBXR, :]
    uv, _ = jh.project(cam, kp)
    return np.asarray(uv)


def worker_keypoints(out):
    import jax
    import numpy as np

    events = _cache_events()
    import jaxhand as jh
    from jaxhand import fitting

    out["import_s"] = _since_start()
    hand = jh.default_hand()
    rest = hand.posed_vertices(np.zeros(25, np.float32))
    cam = jh.default_views(rest, n=1, width=256, height=256)[0]
    truth = _random_posture(hand, 7)
    obs = fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(_keypoint_frames(hand, cam, truth), cam, convention="joints21"))
    jax.block_until_ready(obs)
    out["setup_s"] = _since_start() - out["import_s"]
    t = time.perf_counter()
    fit = jax.block_until_ready(fitting.fit_pose(hand, obs, root="estimate"))
    out["first_call_s"] = time.perf_counter() - t
    out["ready_s"] = _since_start()
    t = time.perf_counter()
    jax.block_until_ready(fitting.fit_pose(hand, obs, root="estimate"))
    out["warm_call_s"] = time.perf_counter() - t
    out["angle_error_deg"] = float(np.degrees(np.mean(np.abs(np.asarray(fit.theta) - truth))))
    true_kp = np.asarray(hand.kinematics(truth).keypoints)
    fit_kp = np.asarray(jh.forward_kinematics(fit.skeleton, fit.theta, fit.root).keypoints)
    out["joint_error_mm"] = float(1e3 * np.mean(np.linalg.norm(fit_kp - true_kp, axis=-1)))
    out.update(events)


def worker_pose(out):
    import jax
    import jax.numpy as jnp
    import numpy as np

    events = _cache_events()
    import jaxhand as jh

    out["import_s"] = _since_start()
    hand = jh.default_hand()
    theta = jnp.asarray(np.linspace(-0.2, 0.8, 25), jnp.float32)
    jax.block_until_ready(hand)
    out["setup_s"] = _since_start() - out["import_s"]
    t = time.perf_counter()
    jax.block_until_ready(hand.pose(theta))
    out["first_call_s"] = time.perf_counter() - t
    out["ready_s"] = _since_start()
    t = time.perf_counter()
    jax.block_until_ready(hand.pose(theta))
    out["warm_call_s"] = time.perf_counter() - t

    grad = jax.grad(lambda th: jnp.sum(hand.pose(th)[0][:, 2]))
    t = time.perf_counter()
    jax.block_until_ready(grad(theta))
    out["grad_first_call_s"] = time.perf_counter() - t
    t = time.perf_counter()
    jax.block_until_ready(grad(theta))
    out["grad_warm_call_s"] = time.perf_counter() - t
    out.update(events)


def worker_editor(out):
    import numpy as np

    events = _cache_events()
    from jaxhand.render.gui.model import EditorModel, load_default_hand

    out["import_s"] = _since_start()
    hand = load_default_hand()
    out["setup_s"] = _since_start() - out["import_s"]
    t = time.perf_counter()
    model = EditorModel(hand)
    mask = np.zeros(25, bool)
    mask[6] = True
    values = np.zeros(25, np.float32)
    values[6] = 0.6
    model.solve_pinned(mask, values)
    out["first_call_s"] = time.perf_counter() - t
    out["ready_s"] = _since_start()
    values[6] = 0.9
    t = time.perf_counter()
    model.solve_pinned(mask, values)
    out["warm_call_s"] = time.perf_counter() - t
    out.update(events)


def worker_silhouettes(out):
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import jax
    import numpy as np

    events = _cache_events()
    import jaxhand as jh
    from jaxhand import fitting
    from jaxhand.render.rasterizer import Renderer

    out["import_s"] = _since_start()
    size, steps = (64, 4) if QUICK else (128, 15)
    hand = jh.default_hand()
    faces = np.asarray(hand.faces)
    rest = hand.posed_vertices(np.zeros(25, np.float32))
    cams = jh.default_views(rest, n=3, width=size, height=size)
    truths = [_random_posture(hand, 100 + p) for p in range(2)]
    with Renderer(size, size) as r:
        masks = [r.silhouette(np.asarray(hand.posed_vertices(t)), faces, cams) for t in truths]
    out["setup_s"] = _since_start() - out["import_s"]
    out["size_px"] = size
    fits, times = [], []
    for m in masks:
        obs = fitting.Observations(silhouettes=fitting.SilhouetteObs(m, cams))
        t = time.perf_counter()
        fits.append(jax.block_until_ready(fitting.fit_pose(hand, obs, parametrisation="inputs", schedule="auto", max_steps=steps)))
        times.append(time.perf_counter() - t)
        if len(times) == 1:
            out["ready_s"] = _since_start()
    out["first_call_s"], out["warm_call_s"] = times
    out["steps_first"], out["steps_warm"] = int(fits[0].n_steps), int(fits[1].n_steps)
    out["stage_steps"] = [list(f.stage_steps) for f in fits]
    out["warm_s_per_step"] = times[1] / max(int(fits[1].n_steps), 1)
    degs, mms = [], []
    for fit, truth in zip(fits, truths):
        degs.append(float(np.degrees(np.mean(np.abs(np.asarray(fit.theta) - truth)))))
        d = np.asarray(hand.posed_vertices(fit.theta)) - np.asarray(hand.posed_vertices(truth))
        mms.append(float(1e3 * np.mean(np.linalg.norm(d, axis=-1))))
    out["angle_error_deg"], out["vertex_error_mm"] = float(np.mean(degs)), float(np.mean(mms))
    out.update(events)


# The options of the silhouette fit (issue 15's table): (label, fit_pose keywords); 15 steps a
# stage unless given. One process: each option's first fit compiles where its static shapes are
# new, its second (the other posture) is timed warm.
SILHOUETTE_OPTIONS = (
    ("default: sigmas (32, 1), (64, 0.5), (128, 0.25), prior 3.75 (noise 0.61), 15 steps a stage, coarse stages "
     "end at a gain below 1e-3 (ftol)", {}),
    ("no early stop (ftol 0: every stage to max_steps)", {"ftol": (0.0, 0.0)}),
    ("ftol 1e-3 on every stage", {"ftol": (1e-3, 1e-3)}),
    ("ftol 3e-3 on the coarse stages", {"ftol": (3e-3, 0.0)}),
    ("ftol 1e-2 on the coarse stages, 20 steps a stage", {"ftol": (1e-2, 0.0), "max_steps": 20}),
    ("prior 2.5 (noise 0.5)", {"prior": 2.5}),
    ("prior 5 (noise 0.71)", {"prior": 5.0}),
    ("sigmas (32, 2), (64, 1), (128, 0.25), prior 2.5 (the earlier default)", {"schedule": ((32, 2.0), (64, 1.0), (128, 0.25)), "prior": 2.5}),
    ("sigmas (32, 2), (64, 1), (128, 0.25)", {"schedule": ((32, 2.0), (64, 1.0), (128, 0.25))}),
    ("final sigma 0.1", {"schedule": ((32, 1.0), (64, 0.5), (128, 0.1))}),
    ("20 steps a stage", {"max_steps": 20}),
    ("10 steps a stage", {"max_steps": 10}),
)


def worker_silhouette_options(out):
    """`fit_pose` from 3 silhouettes at 128 px with each of `SILHOUETTE_OPTIONS`: steps, warm time
    per step, angle and vertex errors (mean over the two postures)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import jax
    import numpy as np

    import jaxhand as jh
    from jaxhand import fitting
    from jaxhand.fitting.silhouette_solver import StageLevenbergMarquardt
    from jaxhand.render.rasterizer import Renderer

    size = 64 if QUICK else 128
    hand = jh.default_hand()
    faces = np.asarray(hand.faces)
    cams = jh.default_views(hand.posed_vertices(np.zeros(25, np.float32)), n=3, width=size, height=size)
    truths = [_random_posture(hand, 100 + p) for p in range(2)]
    with Renderer(size, size) as r:
        masks = [r.silhouette(np.asarray(hand.posed_vertices(t)), faces, cams) for t in truths]
    rows = []
    for label, kw in SILHOUETTE_OPTIONS:
        kw = dict(kw)
        kw.setdefault("max_steps", 4 if QUICK else 15)
        if "ftol" in kw:  # (coarse stages, last stage): the stages' solver with those ftols
            coarse, final = kw.pop("ftol")
            kw["solver"] = StageLevenbergMarquardt(1e-5, 1e-5, ftol=coarse, final_ftol=final)
        if QUICK and "schedule" in kw:
            kw["schedule"] = tuple((h // 2, sg) for h, sg in kw["schedule"])
        times, degs, mms, steps, stage_steps = [], [], [], [], []
        for m, truth in zip(masks, truths):
            obs = fitting.Observations(silhouettes=fitting.SilhouetteObs(m, cams))
            t = time.perf_counter()
            fit = jax.block_until_ready(fitting.fit_pose(hand, obs, parametrisation="inputs", **kw))
            times.append(time.perf_counter() - t)
            steps.append(int(fit.n_steps))
            stage_steps.append(list(fit.stage_steps))
            degs.append(float(np.degrees(np.mean(np.abs(np.asarray(fit.theta) - truth)))))
            d = np.asarray(hand.posed_vertices(fit.theta)) - np.asarray(hand.posed_vertices(truth))
            mms.append(float(1e3 * np.mean(np.linalg.norm(d, axis=-1))))
        rows.append({
            "case": f"silhouettes option: {label}", "warm_call_s": times[1], "steps_warm": steps[1],
            "warm_s_per_step": times[1] / max(steps[1], 1), "angle_error_deg": float(np.mean(degs)),
            "vertex_error_mm": float(np.mean(mms)), "angle_error_deg_per_posture": [round(d, 2) for d in degs], "size_px": size,
            "stage_steps": stage_steps,
        })
        print(rows[-1], flush=True)
    out["rows"] = rows


def worker_silhouettes_autodiff(out):
    """The baseline: the same fits with the stages' Jacobian by JAX's forward mode through
    `soft_silhouette` (one pass per parameter) on the full mesh, as `fit_pose` did before
    `jaxhand.fitting.silhouette_solver` (its coarse meshes and one-pass Jacobian switched off
    here; the stages share one program and a measured pair capacity, as `fit_pose` now does)."""
    from jaxhand.fitting import pose_stages
    from jaxhand.fitting.pose_residuals import PoseSetup

    pose_stages.stage_hand = lambda hand, *args, **kwargs: hand
    pose_stages.PoseSetup = lambda parametrisation, free, size, sigma, max_pairs, one_pass=False, **kwargs: PoseSetup(
        parametrisation, free, size, sigma, max_pairs, False, **kwargs
    )
    worker_silhouettes(out)


def worker_batched(out):
    import jax
    import numpy as np

    events = _cache_events()
    import jaxhand as jh
    from jaxhand import fitting

    sys.path.insert(0, str(HERE))
    from _common import best_time

    out["import_s"] = _since_start()
    hand = jh.default_hand()
    rest = hand.posed_vertices(np.zeros(25, np.float32))
    cam = jh.default_views(rest, n=1, width=256, height=256)[0]
    rng = np.random.default_rng(0)
    taus = rng.uniform(0.0, 0.8, (N_BATCH, 25)).astype(np.float32) * (rng.uniform(size=(N_BATCH, 25)) < 0.3)
    thetas = np.asarray(hand.natural(taus))
    pixels = _keypoint_frames(hand, cam, thetas)
    obs = fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(pixels[:, None], cam, convention="joints21"))
    out["setup_s"] = _since_start() - out["import_s"]
    out["frames"] = N_BATCH

    def run():
        return jax.block_until_ready(fitting.fit_pose(hand, obs, root="estimate"))

    t = time.perf_counter()
    fit = run()
    out["first_call_s"] = time.perf_counter() - t
    best = best_time(run, repeat=3)
    out["warm_call_s"] = best
    out["frames_per_s"] = N_BATCH / best
    out["angle_error_deg"] = float(np.degrees(np.mean(np.abs(np.asarray(fit.theta) - thetas))))
    out["converged_fraction"] = float(np.mean(np.asarray(fit.converged)))

    # the baseline: the same solver program under XLA's default CPU options (YNNPACK fusions on),
    # compiled here and timed alternately with the shipped one (the machine's drift hits both)
    from jaxhand.fitting import pose_keypoints

    shipped = pose_keypoints._solve_keypoints_jit
    default = pose_keypoints._solve_keypoints_other  # what other backends compile: XLA's default options
    ours, theirs = [], []
    try:
        pose_keypoints._solve_keypoints_jit = default
        run()  # compiles
        for _ in range(4):
            pose_keypoints._solve_keypoints_jit = shipped
            ours.append(best_time(run, repeat=1))
            pose_keypoints._solve_keypoints_jit = default
            theirs.append(best_time(run, repeat=1))
    finally:
        pose_keypoints._solve_keypoints_jit = shipped
    out["frames_per_s_alternating"] = N_BATCH / min(ours)
    out["default_xla_frames_per_s"] = N_BATCH / min(theirs)
    out["speedup_vs_default_xla"] = min(theirs) / min(ours)

    # the naive loop: the single-frame fit, frame by frame (compiled once, warm)
    n_loop = 32
    single = [fitting.Observations(keypoints_2d=fitting.Keypoints2DObs(pixels[i], cam, convention="joints21")) for i in range(n_loop)]
    jax.block_until_ready(fitting.fit_pose(hand, single[0], root="estimate"))
    t = time.perf_counter()
    for o in single:
        jax.block_until_ready(fitting.fit_pose(hand, o, root="estimate"))
    out["loop_frames_per_s"] = n_loop / (time.perf_counter() - t)

    try:
        import mediapipe  # noqa: F401
    except Exception as e:  # the `detect` extra is optional
        out["mediapipe"] = f"not importable here ({type(e).__name__}: {e})"
    else:
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from jaxhand.fitting import detect_landmarks
        from jaxhand.render.rasterizer import Renderer

        with Renderer(256, 256) as r:
            images = np.stack([r.rgb(np.asarray(hand.posed_vertices(thetas[i])), np.asarray(hand.faces), cam) for i in range(16)])
        found = detect_landmarks(images).found  # the models load, and a first pass
        # timed as the fit is: the best of 3 warm runs
        out["mediapipe_ms_per_frame"] = 1e3 * best_time(lambda: detect_landmarks(images), repeat=3) / len(images)
        out["mediapipe_found_fraction"] = float(np.mean(found))
        out["fit_ms_per_frame"] = 1e3 / out["frames_per_s"]
    out.update(events)


WORKERS = {
    "keypoints": worker_keypoints,
    "pose": worker_pose,
    "editor": worker_editor,
    "silhouettes": worker_silhouettes,
    "silhouettes_autodiff": worker_silhouettes_autodiff,
    "silhouette_options": worker_silhouette_options,
    "batched": worker_batched,
}


# ------------------------------------------------------------------------------------------
# The driver


def run_worker(case: str, cache: Path, *, traced: bool = False) -> dict:
    """One case in a fresh process over the cache folder `cache`; `traced`: with
    `jaxhand.program_store` off (every program traced, its compiled form still loaded)."""
    env = dict(os.environ, JAXHAND_COMPILATION_CACHE=str(cache))
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", case] + (["--quick"] if QUICK else [])
    cmd += ["--traced"] if traced else []
    t = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"worker {case} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    out = json.loads(lines[-1][len("RESULT "):])
    out["process_s"] = wall
    return out


def cli_rows() -> list[dict]:
    exe = shutil.which("jaxhand", path=str(Path(sys.executable).parent)) or shutil.which("jaxhand")
    base = [exe] if exe else [sys.executable, "-c", "from jaxhand.render.cli import main; main()"]
    rows = []
    for sub in ([], ["demo"], ["pose"], ["gui"], ["track"]):
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            proc = subprocess.run(base + sub + ["--help"], capture_output=True, text=True)
            best = min(best, time.perf_counter() - t)
            if proc.returncode != 0:
                raise RuntimeError(f"jaxhand {' '.join(sub)} --help failed: {proc.stderr[-2000:]}")
        rows.append({"case": f"cli: jaxhand {' '.join(sub + ['--help'])}", "process_s": best, "target": "<= 0.5 s", "met": best <= 0.5})
    return rows


TARGETS = {
    # case: (field, first-ever target, warm-cache target)
    "keypoints": ("first_call_s", 5.0, 2.0),
    "pose": ("first_call_s", None, 1.0),
    "editor": ("ready_s", None, 3.0),
    "silhouettes": ("first_call_s", 20.0, None),
}


def main() -> None:
    sys.path.insert(0, str(HERE))
    from _common import write_results

    rows = cli_rows() if CASES is None or "cli" in CASES else []
    for r in rows:
        print(r, flush=True)
    details = {}
    for case in ("keypoints", "pose", "editor", "silhouettes", "batched"):
        if CASES is not None and case not in CASES:
            continue
        cache = Path(tempfile.mkdtemp(prefix=f"jaxhand-ttr-{case}-"))
        try:
            labels = ["empty cache (first run ever)", "warm cache (second process)"]
            if case in ("keypoints", "pose", "editor"):  # the baseline: programs traced in every process
                labels.append("warm cache, traced (baseline: no stored traces)")
            for label in labels:
                if "traced" in label:  # a first traced process stores the traced programs' compiled forms
                    run_worker(case, cache, traced=True)
                out = run_worker(case, cache, traced="traced" in label)
                details[f"{case}, {label}"] = out
                row = {"case": f"{case}, {label}"}
                row.update(out)
                field, first_t, warm_t = TARGETS.get(case, (None, None, None))
                target = first_t if label.startswith("empty") else warm_t
                if field is not None and target is not None:
                    row["target"] = f"{field} <= {target:g} s"
                    row["met"] = bool(out[field] <= target)
                if case == "silhouettes" and label.startswith("empty"):
                    acc = out["angle_error_deg"] <= 3 and out["vertex_error_mm"] <= 3
                    row["target"] = row.get("target", "") + "; warm_call_s <= 5 s at <= 3 deg, <= 3 mm"
                    row["met"] = bool(row.get("met", True) and out["warm_call_s"] <= 5 and acc)
                if case == "batched":
                    row["target"] = ">= 2000 frames/s"
                    row["met"] = bool(out["frames_per_s"] >= 2000)
                rows.append(row)
                print(row, flush=True)
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    # the baseline of the silhouette rows: one process with an empty cache (the run dominates)
    if CASES is None or "silhouettes" in CASES:
        cache = Path(tempfile.mkdtemp(prefix="jaxhand-ttr-baseline-"))
        try:
            out = run_worker("silhouettes_autodiff", cache)
        finally:
            shutil.rmtree(cache, ignore_errors=True)
        row = {"case": "silhouettes, baseline: autodiff Jacobian on the full mesh, empty cache"}
        row.update(out)
        rows.append(row)
        print(row, flush=True)
    if CASES is None or "silhouette_options" in CASES:
        cache = Path(tempfile.mkdtemp(prefix="jaxhand-ttr-options-"))
        try:
            rows += run_worker("silhouette_options", cache)["rows"]
        finally:
            shutil.rmtree(cache, ignore_errors=True)
    rerun = ""
    if CASES is not None:  # merge into the previous run's rows
        old = json.loads((HERE / "results" / "time_to_result.json").read_text())["rows"]
        if "silhouette_options" in CASES:  # the options rerun as a set (a renamed option leaves no stale row)
            old = [r for r in old if not r["case"].startswith("silhouettes option")]
        new = {r["case"]: r for r in rows}
        rows = [new.pop(r["case"], r) for r in old] + list(new.values())
        rerun = f"Rows rerun in this run: {', '.join(CASES)} (the others from the previous full run). "
    notes = (
        "Each row is a fresh subprocess; 'empty cache' points JAXHAND_COMPILATION_CACHE at a new folder, 'warm cache' is a "
        "second process on the same folder. Times [s]: import_s (imports), setup_s (hand, cameras, observations), "
        "first_call_s (the first call: compile or cache load, plus run), warm_call_s (the call again, run only), ready_s "
        "(process start to first result), process_s (the whole subprocess). cache_hits / cache_misses: JAX's "
        "persistent-cache events. Float32 (JAX's default, what a new user gets). 'silhouettes option' rows: one process "
        "(cache empty at its start), each option's fit of the second posture timed (warm where the option's programs "
        "exist already), errors the mean over both postures (angle_error_deg_per_posture). "
        f"{'Quick mode. ' if QUICK else ''}{rerun}Load average at the end: {os.getloadavg()}."
    )
    write_results("time_to_result", ordered(rows), title="Time to first result (issue 15)", notes=notes,
                  extra={"load_average": os.getloadavg(), "quick": QUICK})


ORDER = (
    "case", "first_call_s", "warm_call_s", "target", "met", "ready_s", "process_s", "import_s", "setup_s", "cache_hits",
    "cache_misses", "angle_error_deg", "vertex_error_mm", "joint_error_mm", "steps_warm", "warm_s_per_step", "frames",
    "frames_per_s", "default_xla_frames_per_s", "speedup_vs_default_xla", "fit_ms_per_frame", "loop_frames_per_s", "mediapipe_ms_per_frame",
)


def ordered(rows: list[dict]) -> list[dict]:
    """The rows with the key columns first (the Markdown table takes its columns in order) and
    the command-line rows last."""
    rows = sorted(rows, key=lambda r: r["case"].startswith("cli"))
    return [{k: r[k] for k in ORDER if k in r} | {k: v for k, v in r.items() if k not in ORDER} for r in rows]


if __name__ == "__main__":
    if "--worker" in sys.argv:
        result: dict = {}
        if "--traced" in sys.argv:
            from jaxhand import program_store

            program_store.store_programs(False)
        WORKERS[sys.argv[sys.argv.index("--worker") + 1]](result)
        print("RESULT " + json.dumps(result), flush=True)
    else:
        main()
