"""Inverse pose estimation and K/W from silhouettes: wall time, steps and accuracy (issue 6).

Synthetic, ground truth known. Targets are rendered with the moderngl `Renderer` (hard
silhouettes), never with `soft_silhouette`, so the fits are not circular. Ground-truth postures
are natural postures (with joint limits) under random sparse inputs on every finger.

Rows:
- ``pose, 3 views (inputs)``: `fit_pose` ("inputs": τ̂ on all 25 DOF, L2 prior) from 3 views at 128x128 (the default schedule: 32 px / sigma 1 px²,
  64 px / sigma 0.5 px², 128 px / sigma 0.25 px², 15 steps each), started from the rest posture (completion at τ̂ = 0): first call
  (compile + run) and the call for a second posture (same shapes: run only), steps, mean joint-angle error [deg], mean vertex
  error [mm]. Targets: <= 3 deg and <= 3 mm. ``(angles)``: the bounded-angle parametrisation
  with the energy prior, for comparison.
- ``pose, 1 view (inputs)``: the same from view 0 alone (figures reported, no target).
- ``paper case``: thumb and middle angles known; the energy completion (`complete_posture`)
  against the truth, and `fit_pose` ("inputs" on the index, ring and little DOF) with one view,
  each of the three views in turn (the orbit azimuths 0, 120, 240 deg about the finger axis).
- ``K/W``: `fit_dynamics_silhouettes` of K[I2x], K[I3x], K[M2x], W[I3x-I4x] from 3 views at
  64x64 of driven motions (known τ̂), truth = default dynamics with those four scaled by
  1.25, 0.8, 1.2, 0.75; start = the default. Target: every parameter within 15%. The row also
  gives the fit's status and the parameters its identifiability report flags (relative
  standard error above 10%): a parameter the motions hardly move is flagged, not trusted.

Run: ``python benchmarks/pose_fit.py [--quick]`` (writes benchmarks/results/pose_fit.json, .md);
``--kw-only`` reruns the K/W row alone into the existing results.
"""

from __future__ import annotations

import os
import re
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
import equinox as eqx  # noqa: E402
import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from _common import sparse_flexion_inputs, write_results  # noqa: E402

from jaxhand.camera import default_views  # noqa: E402
from jaxhand.equilibrium import complete_posture  # noqa: E402
from jaxhand.fitting import Observations, SilhouetteObs, fit_pose  # noqa: E402
from jaxhand.fitting.silhouette_dynamics import SilhouetteMotions, fit_dynamics_silhouettes  # noqa: E402
from jaxhand.hand import default_hand  # noqa: E402
from jaxhand.render.rasterizer import Renderer  # noqa: E402
from jaxhand.skeleton import DOF_NAMES  # noqa: E402

QUICK = "--quick" in sys.argv


def random_posture(hand, key):
    """A natural posture under sparse inputs (`sparse_flexion_inputs`) and those inputs."""
    tau = jnp.asarray(sparse_flexion_inputs(key))
    return hand.natural(tau), tau


def errors(hand, theta, truth):
    deg = float(np.rad2deg(np.mean(np.abs(np.asarray(theta - truth)))))
    mm = float(1e3 * np.mean(np.linalg.norm(np.asarray(hand.posed_vertices(theta) - hand.posed_vertices(truth)), axis=-1)))
    return deg, mm


def kw_rows(hand, steps) -> list[dict]:
    """K and W from silhouettes: `fit_dynamics_silhouettes` of four parameters, with its
    identifiability report (status, flagged parameters and their standard errors)."""
    faces = np.asarray(hand.faces)
    rest = hand.posed_vertices(jnp.zeros(25))
    rows = []
    small = 64
    cams_s = default_views(rest, n=3, width=small, height=small)
    k_names, w_names = ("I2x", "I3x", "M2x"), ("I3x-I4x",)
    scale_k, scale_w = (1.25, 0.8, 1.2), (0.75,)
    dyn0 = hand.dynamics
    labels = [f"{a}-{b}" for a, b in dyn0.pair_names]
    k = dyn0.stiffness
    for n, s in zip(k_names, scale_k):
        k = k.at[DOF_NAMES.index(n)].multiply(s)
    w = dyn0.gains
    for n, s in zip(w_names, scale_w):
        w = w.at[labels.index(n)].multiply(s)
    truth_dyn = eqx.tree_at(lambda d: (d.stiffness, d.gains), dyn0, (k, w))  # θ₀, A, c kept
    # Each motion drives its DOF to the given angles [rad] above the relaxed hand under the
    # truth's energy: the inputs are scaled to the springs (the calibrated energy's springs
    # differ a hundredfold, so fixed inputs in N·m would close the whole hand on some DOF).
    motions = [{"I2x": 0.7}, {"I3x": 0.8}, {"I4x": 0.6}, {"M2x": 0.7}, {"I2x": 0.4, "I3x": 0.4}]
    h_inv = np.linalg.inv(np.asarray(truth_dyn.hessian()))
    taus = []
    for m in motions:
        idx = [DOF_NAMES.index(n) for n in m]
        t = np.zeros(len(DOF_NAMES))
        t[idx] = np.linalg.solve(h_inv[np.ix_(idx, idx)], np.array(list(m.values())))
        taus.append(t)
    tau = jnp.asarray(np.stack(taus))
    from jaxhand.equilibrium import natural_posture

    thetas = natural_posture(truth_dyn, tau)
    with Renderer(small, small) as r:
        masks = r.silhouette(np.asarray(hand.posed_vertices(thetas)), faces, cams_s)
    data = SilhouetteMotions(masks, cams_s, tau_hat=tau)
    t0 = time.perf_counter()
    try:
        kw = fit_dynamics_silhouettes(dyn0, hand, data, stiffness=k_names, gains=w_names, sigma=0.5, max_steps=steps)
    except Exception as e:  # a failed fit is a result too: the table says so instead of losing the run
        inner = re.findall(r"Error: (.+)", str(e))  # equinox puts the message of the check inside
        msg = inner[-1] if inner else (str(e).splitlines() or [""])[0]
        print("K/W failed:", type(e).__name__, msg, flush=True)
        rows.append({"case": "K/W from silhouettes (3 views, 64 px, 5 driven motions)", "size_px": small,
                     "target": "<= 15%", "met": False, "note": f"failed: {type(e).__name__}: {msg}"})
        kw = None
    wall = time.perf_counter() - t0
    if kw is not None:
        rel_k = np.asarray(kw.stiffness) / np.asarray(truth_dyn.stiffness)[[DOF_NAMES.index(n) for n in k_names]] - 1
        rel_w = np.asarray(kw.gains) / np.asarray(truth_dyn.gains)[[labels.index(n) for n in w_names]] - 1
        rel = {f"K[{n}]": float(e) for n, e in zip(k_names, rel_k)} | {f"W[{n}]": float(e) for n, e in zip(w_names, rel_w)}
        print("K/W relative errors", rel, "steps", int(kw.n_steps), "wall", wall, flush=True)
        worst = float(np.max(np.abs(list(rel.values()))))
        rows.append({"case": "K/W from silhouettes (3 views, 64 px, 5 driven motions)", "size_px": small,
                     "steps": int(kw.n_steps), "first_call_s": wall, "max_rel_error": worst,
                     "target": "<= 15%", "met": bool(worst <= 0.15), "status": kw.status,
                     "flagged": "; ".join(f"{n} std error {se:.0%}" for n, se, bad in zip(
                         kw.report.names, np.asarray(kw.report.std_error), np.asarray(kw.report.poorly_determined)) if bad) or "none",
                     "note": "; ".join(f"{n} {100 * e:+.1f}%" for n, e in rel.items()) + " (start errors -20%, +25%, -17%, +33%)"})
        print(kw.report.summary(), flush=True)
    return rows


def main():
    hand = default_hand()
    faces = np.asarray(hand.faces)
    rest = hand.posed_vertices(jnp.zeros(25))
    size = 128
    cams = default_views(rest, n=3, width=size, height=size)
    rows = []
    renderer = Renderer(size, size)

    def masks_of(theta, cameras):
        return renderer.silhouette(np.asarray(hand.posed_vertices(theta)), faces, cameras)

    schedule = "auto"  # (32 px, sigma 1), (64 px, sigma 0.5), (128 px, sigma 0.25)
    steps = 6 if QUICK else 15
    n_postures = 1 if QUICK else 2

    # --- pose from 3 views and from 1 view
    cases = (
        (3, "inputs", True, "pose, 3 views (inputs)"),
        (3, "angles", False, "pose, 3 views (angles, 1 posture)"),
        (1, "inputs", False, "pose, 1 view (inputs)"),
    )
    for views, mode, timed_twice, label in cases:
        degs, mms, nsteps, ious, first, wall = [], [], [], [], None, None
        for p in range(1 if "1 posture" in label else n_postures):
            truth, _ = random_posture(hand, 100 + p)
            obs = Observations(silhouettes=SilhouetteObs(masks_of(truth, cams[:views]), cams[:views]))
            t0 = time.perf_counter()
            fit = fit_pose(hand, obs, parametrisation=mode, schedule=schedule, max_steps=steps)
            if p == 0:
                first = time.perf_counter() - t0
            elif wall is None:  # the same shapes again (another posture): run time without compilation
                wall = time.perf_counter() - t0
                wall_steps = int(fit.n_steps)
            d, m = errors(hand, fit.theta, truth)
            d0, m0 = errors(hand, complete_posture(hand.dynamics, jnp.zeros(25, bool), jnp.zeros(25), limits=hand.limits), truth)
            degs.append(d)
            mms.append(m)
            nsteps.append(int(fit.n_steps))
            ious.append(float(np.mean(np.asarray(fit.iou))))
            per = np.rad2deg(np.abs(np.asarray(fit.theta - truth)))
            worst = ", ".join(f"{DOF_NAMES[i]} {per[i]:.1f}" for i in np.argsort(per)[::-1][:4])
            print(f"{label} #{p}: {d:.2f} deg, {m:.2f} mm (start {d0:.2f} deg, {m0:.2f} mm), steps {fit.stage_steps}, "
                  f"IoU {ious[-1]:.3f}, worst DOF [deg] {worst}", flush=True)
        row = {
            "case": label,
            "size_px": size,
            "postures": len(degs),
            "mean_angle_error_deg": float(np.mean(degs)),
            "mean_vertex_error_mm": float(np.mean(mms)),
            "steps": float(np.mean(nsteps)),
            "first_call_s": first,
            "mean_iou": float(np.mean(ious)),
        }
        if timed_twice and wall is not None:
            row["run_s"] = wall  # second posture, same shapes: no compilation
            row["run_steps"] = wall_steps
            row["compile_s"] = first - wall  # first call minus a run of the same step count
        if views == 3:
            row["target"] = "<= 3 deg and <= 3 mm"
            row["met"] = bool(row["mean_angle_error_deg"] <= 3 and row["mean_vertex_error_mm"] <= 3)
        rows.append(row)

    # --- the paper's case: thumb and middle known; then one silhouette view (each view in turn)
    known = np.array([n[0] in "TM" for n in DOF_NAMES])
    free = ~known
    free_inputs = [n for n in DOF_NAMES if n[0] in "IRL"]
    n_paper = 1 if QUICK else 3
    truths = [random_posture(hand, 200 + p)[0] for p in range(n_paper)]
    comps = [complete_posture(hand.dynamics, jnp.asarray(known), t, limits=hand.limits) for t in truths]

    def unknown_deg(theta, truth):
        return float(np.rad2deg(np.mean(np.abs(np.asarray(theta - truth))[free])))

    c_err = [errors(hand, c, t) for c, t in zip(comps, truths)]
    c_unk = [unknown_deg(c, t) for c, t in zip(comps, truths)]
    rows.append({"case": "paper case: energy completion (thumb, middle known)", "postures": n_paper,
                 "mean_angle_error_deg": float(np.mean([e[0] for e in c_err])),
                 "mean_angle_error_unknown_deg": float(np.mean(c_unk)),
                 "mean_vertex_error_mm": float(np.mean([e[1] for e in c_err])),
                 "note": f"angle error over all 25 DOF, and over the {int(free.sum())} unknown ones"})
    print("paper case completion", c_err, c_unk, flush=True)
    for view in range(3):
        s_err, s_unk = [], []
        for p, truth in enumerate(truths):
            obs = Observations(known_mask=jnp.asarray(known), known_values=truth,
                               silhouettes=SilhouetteObs(masks_of(truth, cams[view:view + 1]), cams[view:view + 1]))
            fit = fit_pose(hand, obs, parametrisation="inputs", input_dofs=free_inputs, schedule=schedule, max_steps=steps)
            s_err.append(errors(hand, fit.theta, truth))
            s_unk.append(unknown_deg(fit.theta, truth))
            print(f"paper case #{p} + view {view}: {s_err[-1]} (completion {c_err[p]})", flush=True)
        d, m = float(np.mean([e[0] for e in s_err])), float(np.mean([e[1] for e in s_err]))
        rows.append({"case": f"paper case + 1 silhouette view (view {view})", "postures": n_paper, "size_px": size,
                     "mean_angle_error_deg": d, "mean_angle_error_unknown_deg": float(np.mean(s_unk)),
                     "mean_vertex_error_mm": m,
                     "reduction_angle": float(1 - d / np.mean([e[0] for e in c_err])),
                     "reduction_vertex": float(1 - m / np.mean([e[1] for e in c_err]))})

    rows += kw_rows(hand, steps)
    renderer.close()
    notes = (
        "float64 on CPU (2 cores shared with other work); each fit_pose row: the default schedule (32 px, sigma 1), "
        "(64 px, sigma 0.5), (128 px, sigma 0.25), "
        f"max {steps} Levenberg-Marquardt steps per stage, start at the rest posture; angle errors are means over the "
        "25 DOF, vertex errors means over the skin vertices. Targets rendered by the moderngl rasterizer. "
        "K/W: four parameters (K of I2x, I3x, M2x; W of the I3x-I4x coupling), the rest held at the truth: "
        "a silhouette sees visible flexion, so only springs of driven, visible DOF and the DIP-PIP gain are fitted."
    )
    write_results("pose_fit", rows, title="fit_pose and K/W from silhouettes (issue 6)", notes=notes, extra={"quick": QUICK})


def kw_only() -> None:
    """Rerun only the K/W rows and put them in place of those in the existing results."""
    import json

    path = Path(__file__).resolve().parent / "results" / "pose_fit.json"
    old = json.loads(path.read_text())
    new = kw_rows(default_hand(), 6 if QUICK else 15)
    rows = [r for r in old["rows"] if not r["case"].startswith("K/W")] + new
    notes = old["notes"].split("\n\nK/W rows rerun")[0]
    notes += "\n\nK/W rows rerun alone (`python benchmarks/pose_fit.py --kw-only`) after the rest of the table."
    write_results("pose_fit", rows, title=old["title"], notes=notes, extra={"quick": old.get("quick", QUICK)})


if __name__ == "__main__":
    kw_only() if "--kw-only" in sys.argv else main()
