"""Rendered marker motion capture (paper §2.4): detection speed and the pipeline's angle errors.

Rows, all measured in this run:

- **Marker detection frames/s at 512x512** (`jaxhand.fitting.mocap.detect_markers`, five markers, on
  rendered, blurred, noisy capture frames) against a plain scikit-image peer that does the
  same job the obvious way (``skimage.color.rgb2hsv`` of the whole frame, one threshold and one
  ``skimage.measure.label`` + ``regionprops`` per colour). Both find the same centroids (checked).
  No compilation is involved (NumPy / scikit-image); the first call is reported apart.
- **Capture cost per frame** (render, markers ray-cast onto the skin, blur, noise) at 512x512.
- **The skeleton fit** (`jaxhand.fitting.mocap.fit_finger_angles`: one vmapped optimistix
  Levenberg-Marquardt solve over a finger's frames) against the per-frame loop it replaced
  (scipy ``least_squares``, MINPACK LM, on the same residual with its value and Jacobian
  compiled by JAX), over all fingers at 256x256: run time per frame, first calls (compilation)
  apart, and in how many frames our fit's cost is at most scipy's.
- **Angle errors** of the marker pipeline against the true joint angles, per finger, for the
  paper's segment angles in the flexion plane (``plane``), the 2-D image angles (``image``) and
  the default ``auto`` (plane, else the skeleton fit), at 256x256 and 512x512.
- **End to end**: render → detect → angles → `estimate_coupling` (both weightings) →
  `fit_dynamics`; RMS error of the natural postures for held-out flexion cycles on the DOF the
  capture observes (`OBSERVED_DOF` of the driven finger), against the reference model the fit
  started from. The subject's energy is drawn around the hand-set one (`handset_dynamics`),
  whose single-finger motion is as individuated as real fingers' (see `main`).

Run: ``python benchmarks/mocap.py`` (``BENCH_QUICK=1`` for a short run).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks._common import best_time, markdown_table, write_results  # noqa: E402

QUICK = bool(os.environ.get("BENCH_QUICK"))


def peer_detect(image, colors, hue_tol=12.0, min_saturation=0.5, min_value=0.35, min_area=4, ambiguity=0.5):
    """The obvious scikit-image implementation (whole-frame HSV, one labelling per colour)."""
    from skimage.color import rgb2hsv
    from skimage.measure import label, regionprops

    hsv = rgb2hsv(image)
    hue = hsv[..., 0] * 360.0
    strong = (hsv[..., 1] > min_saturation) & (hsv[..., 2] > min_value)
    col_h = rgb2hsv(np.asarray(colors, np.float32)[None] / 255.0)[0][:, 0] * 360.0
    uv = np.full((len(colors), 2), np.nan)
    for k, h in enumerate(col_h):
        sel = strong & (np.abs((hue - h + 180.0) % 360.0 - 180.0) <= hue_tol)
        rs = sorted(regionprops(label(sel, connectivity=2)), key=lambda r: r.area, reverse=True)
        if rs and rs[0].area >= min_area and not (len(rs) > 1 and rs[1].area >= ambiguity * rs[0].area):
            uv[k] = (rs[0].centroid[1] + 0.5, rs[0].centroid[0] + 0.5)
    return uv


def peer_skeleton_fit(uv, found, camera, skeleton, finger):
    """The per-frame loop the vmapped solve replaced: scipy `least_squares` (MINPACK
    Levenberg-Marquardt) on the same residual, with its value and Jacobian compiled by JAX."""
    from scipy.optimize import least_squares

    from jaxhand.fitting.mocap import finger_dofs, reprojection

    fun = _peer_fun()
    jac = _peer_jac()
    markers = jnp.asarray(reprojection.marker_index(finger))
    fdof = jnp.asarray(finger_dofs(finger))
    out = np.full((len(uv), len(fdof)), np.nan)
    costs = np.full(len(uv), np.nan)
    for i in range(len(uv)):
        use = found[i].copy()
        use[1:] &= np.cumprod(use[1:]).astype(bool)
        if use[1:].sum() < 2:
            continue
        args = (jnp.asarray(np.where(use[:, None], uv[i], 0.0)), jnp.asarray(use, float), camera, skeleton, fdof, markers, jnp.asarray(0.5))
        sol = least_squares(lambda q: np.asarray(fun(jnp.asarray(q), args)), np.zeros(len(fdof)),
                            jac=lambda q: np.asarray(jac(jnp.asarray(q), args)), method="lm", xtol=1e-10, ftol=1e-12)
        out[i] = (sol.x + np.pi) % (2 * np.pi) - np.pi
        costs[i] = 2 * sol.cost
    return out, costs


_PEER = {}


def _peer_fun():
    from jaxhand.fitting.mocap import reprojection

    return _PEER.setdefault("fun", jax.jit(reprojection.reprojection_residuals))


def _peer_jac():
    from jaxhand.fitting.mocap import reprojection

    return _PEER.setdefault("jac", jax.jit(jax.jacfwd(reprojection.reprojection_residuals)))


def skeleton_fit_rows(session, hand):
    """The skeleton method on every finger's frames: ours (one vmapped optimistix solve per
    finger, one compilation for all fingers) against the per-frame scipy loop, compile and run
    apart, and the fit quality frame by frame (residual cost against scipy's)."""
    from jaxhand.fitting.mocap import finger_dofs, fit_finger_angles, reprojection, track_markers

    tracks = {}
    for f in session.fingers:
        idx = session.frames_of(f)
        t = track_markers(session.frames[idx], f)
        tracks[f] = (np.asarray(t.uv), np.asarray(t.found), session.camera_of(f))
    first = "I"
    uv, found, cam = tracks[first]
    t0 = time.perf_counter()
    fit_finger_angles(uv, found, cam, hand.skeleton, first)
    ours_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    peer_skeleton_fit(uv[:1], found[:1], cam, hand.skeleton, first)
    peer_first = time.perf_counter() - t0
    ours = best_time(lambda: [fit_finger_angles(*tracks[f][:2], tracks[f][2], hand.skeleton, f) for f in session.fingers], repeat=3)
    peer = best_time(lambda: [peer_skeleton_fit(*tracks[f][:2], tracks[f][2], hand.skeleton, f) for f in session.fingers], repeat=1 if QUICK else 3)
    fun = _peer_fun()
    better = worse = fitted = 0
    for f in session.fingers:
        uv, found, cam = tracks[f]
        q = fit_finger_angles(uv, found, cam, hand.skeleton, f)
        _, costs = peer_skeleton_fit(uv, found, cam, hand.skeleton, f)
        for i in np.flatnonzero(np.isfinite(costs) & np.isfinite(q).all(axis=1)):
            use = found[i].copy()
            use[1:] &= np.cumprod(use[1:]).astype(bool)
            args = (jnp.asarray(np.where(use[:, None], uv[i], 0.0)), jnp.asarray(use, float), cam, hand.skeleton,
                    jnp.asarray(finger_dofs(f)), jnp.asarray(reprojection.marker_index(f)), jnp.asarray(0.5))
            c = float(np.sum(np.asarray(fun(jnp.asarray(q[i]), args)) ** 2))
            fitted += 1
            better += c <= costs[i] * (1 + 1e-6) + 1e-9
            worse += c > costs[i] * (1 + 1e-3) + 1e-6
    n = session.n_frames
    return [{
        "what": "skeleton fit, all fingers (method='skeleton')",
        "size": session.frames.shape[1],
        "frames": n,
        "ms_per_frame": 1e3 * ours / n,
        "first_call_s": ours_first,
        "peer_ms_per_frame": 1e3 * peer / n,
        "peer_first_call_s": peer_first,
        "speedup_vs_peer": peer / ours,
        "frames_fitted": fitted,
        "cost_at_most_peer": int(better),
        "cost_worse_than_peer_by_0.1pct": int(worse),
    }]


def angle_rows(session, hand, size, methods=("plane", "image", "auto")):
    from jaxhand.fitting.mocap import MARKERS, OBSERVED_DOF, angles_from_markers, expected_marker_area, track_markers
    from jaxhand.skeleton import DOF_NAMES

    rows = []
    truth = np.asarray(session.theta_true)
    for f in session.fingers:
        idx = session.frames_of(f)
        cam = session.camera_of(f)
        area = expected_marker_area(cam, hand.skeleton, f, session.marker_diameter)
        tracks = track_markers(session.frames[idx], f, expected_area=area)
        uv_err = np.linalg.norm(np.asarray(tracks.uv) - np.asarray(session.markers_uv)[idx, : len(MARKERS[f])], axis=-1)
        obs = [DOF_NAMES.index(d) for d in OBSERVED_DOF[f]]
        for method in methods:
            a, mask = angles_from_markers(tracks, cam, hand.skeleton, method=method)
            err = np.rad2deg(a[:, obs] - truth[idx][:, obs])
            ok = np.isfinite(err)
            e = err[ok]
            rows.append(
                {
                    "what": "angle error",
                    "size": size,
                    "finger": f,
                    "method": method,
                    "dof": " ".join(OBSERVED_DOF[f]),
                    "measured_fraction": float(ok.mean()),
                    "rms_deg": float(np.sqrt(np.mean(e**2))) if e.size else None,
                    "p95_deg": float(np.quantile(np.abs(e), 0.95)) if e.size else None,
                    "max_deg": float(np.abs(e).max()) if e.size else None,
                    "marker_found_fraction": float(np.asarray(tracks.found).mean()),
                    "centroid_err_px_median": float(np.nanmedian(uv_err)),
                }
            )
    return rows


def main():
    from jaxhand.dynamics import handset_dynamics
    from jaxhand.equilibrium import natural_posture
    from jaxhand.fitting.coupling import estimate_coupling
    from jaxhand.fitting.fit import PostureData, fit_dynamics
    from jaxhand.fitting.mocap import MARKER_COLORS, OBSERVED_DOF, detect_markers, session_angles
    from jaxhand.fitting.synthetic import flexion_cycles, sample_dynamics
    from jaxhand.hand import default_hand
    from jaxhand.render.capture import capture_session
    from jaxhand.skeleton import DOF_NAMES

    hand = default_hand()
    # The subject flexes one finger at a time, as the paper's did: around the hand-set energy,
    # whose instructed single-finger motion matches the published individuation of real
    # fingers (benchmarks/results/prior.md: 0.77-0.94 against Hager-Ross & Schieber's
    # 0.91-0.98). The calibrated prior's daily-use coupling (individuation 0.41-0.58) flexes
    # the index with the middle finger, hiding the middle finger's markers in every frame.
    truth = sample_dynamics(handset_dynamics(), jax.random.PRNGKey(3), spread=0.5, slope_spread=0.05)
    subject = eqx.tree_at(lambda h: h.dynamics, hand, truth)
    rows, angle_table, chain_table = [], [], []

    # --- capture at 512x512 and detection speed --------------------------------------------
    n_cycles = 2  # the middle finger keeps its PIP and DIP markers in about a quarter of the frames
    capture_session(subject, jax.random.PRNGKey(0), fingers="I", n_cycles=1, frames_per_cycle=10, width=512, height=512)  # warm-up
    t0 = time.perf_counter()
    s512 = capture_session(subject, jax.random.PRNGKey(5), n_cycles=n_cycles, frames_per_cycle=15, width=512, height=512)
    capture_s = time.perf_counter() - t0
    rows.append({"what": "capture (render + skin markers + blur + noise)", "size": 512, "frames": s512.n_frames,
                 "ms_per_frame": 1e3 * capture_s / s512.n_frames})
    frames = s512.frames
    colors = MARKER_COLORS
    t0 = time.perf_counter()
    detect_markers(frames[0], colors)
    first = time.perf_counter() - t0
    for fr in frames[:10]:  # same answers as the peer
        a, _ = detect_markers(fr, colors)
        b = peer_detect(fr, colors)
        assert np.allclose(a, b, equal_nan=True, atol=1e-6), (a, b)
    sub = frames[: (20 if QUICK else 60)]
    ours = best_time(lambda: [detect_markers(fr, colors) for fr in sub], repeat=3 if QUICK else 5) / len(sub)
    peer = best_time(lambda: [peer_detect(fr, colors) for fr in sub], repeat=3 if QUICK else 5) / len(sub)
    rows.append({"what": "detect_markers (5 colours)", "size": 512, "frames_per_s": 1.0 / ours, "ms_per_frame": 1e3 * ours,
                 "first_call_ms": 1e3 * first, "peer_frames_per_s": 1.0 / peer, "speedup_vs_peer": peer / ours})

    # --- angle errors ------------------------------------------------------------------------
    s256 = capture_session(subject, jax.random.PRNGKey(5), n_cycles=n_cycles, frames_per_cycle=15, width=256, height=256)
    rows += skeleton_fit_rows(s256, subject)
    angle_table += angle_rows(s256, subject, 256)
    angle_table += angle_rows(s512, subject, 512, methods=("auto",))

    # --- end to end ---------------------------------------------------------------------------
    observed = {d for f in "TIMRL" for d in OBSERVED_DOF[f]}
    pairs = [p for p in truth.pair_names if p[0] in observed and p[1] in observed and p[0][0] == p[1][0]]
    held = flexion_cycles(truth, 2, 20, jax.random.PRNGKey(11), noise_deg=0.0)
    want = np.asarray(natural_posture(truth, held.tau_hat))
    finger = np.asarray(held.finger)

    def held_rms(dyn):
        got = np.asarray(natural_posture(dyn, held.tau_hat))
        err = [(got - want)[finger == k][:, [DOF_NAMES.index(d) for d in OBSERVED_DOF[f]]].ravel() for k, f in enumerate("TIMRL")]
        return float(np.rad2deg(np.sqrt(np.mean(np.concatenate(err) ** 2))))

    chain_table.append({"what": "reference model (the fit's start)", "rms_deg": held_rms(handset_dynamics())})
    for size, sess in ((256, s256), (512, s512)):
        angles, mask = session_angles(sess, subject.skeleton)
        for weighting in ("paper", "inverse_variance"):
            coupling = estimate_coupling(jnp.asarray(angles), pairs, weighting, jnp.asarray(mask))
            chain_table.append({"what": "coupling lines only (eq. 8 gains, K of the reference)", "size": size,
                         "weighting": weighting, "rms_deg": held_rms(coupling.to_dynamics(handset_dynamics().stiffness))})
            t0 = time.perf_counter()
            res = fit_dynamics(coupling.to_dynamics(handset_dynamics().stiffness), PostureData(sess.tau_hat, jnp.asarray(angles)))
            fit_s = time.perf_counter() - t0
            chain_table.append({"what": "after fit_dynamics (K, W; A, c from the lines)", "size": size, "weighting": weighting,
                         "rms_deg": held_rms(res.dynamics), "converged": bool(res.converged),
                         "status": res.status, "fit_s_incl_compile": fit_s,
                         "frames": sess.n_frames, "pairs": len(pairs)})

    det = rows[1]
    fitted = [r for r in chain_table if r["what"].startswith("after")]
    notes = (
        "## Angle errors of the marker pipeline (degrees, against the true joint angles)\n\n"
        + markdown_table(angle_table)
        + "\n## End to end: held-out natural postures (RMS degrees on the observed DOF)\n\n"
        + markdown_table(chain_table)
        + f"\nTarget (issue 5): within 3 degrees RMS: {'met' if all(r['rms_deg'] < 3.0 for r in fitted) else 'NOT met'} "
        f"(worst {max(r['rms_deg'] for r in fitted):.2f} deg). The coupling lines alone carry eq. 8's gains, "
        "normalised to a maximum of 1 and with no scale relative to K, so without fit_dynamics they are worse "
        "than the reference model; fit_dynamics refits W from either weighting to the same optimum. "
        "Where it reports 'not identifiable' (converged False), the captured motion leaves some of "
        "K and W undetermined (its identifiability report); the held-out postures, motions of the "
        "same kind, do not need them.\n\n"
    )
    fit = rows[2]
    notes += (
        f"Skeleton fit: {fit['ms_per_frame']:.2f} ms per frame over all fingers ({fit['speedup_vs_peer']:.1f}x the per-frame "
        f"scipy least_squares loop, {fit['peer_ms_per_frame']:.2f} ms); its one compilation serves every finger "
        f"({fit['first_call_s']:.1f} s first call, the peer's {fit['peer_first_call_s']:.1f} s). Cost at most scipy's in "
        f"{fit['cost_at_most_peer']} of {fit['frames_fitted']} frames, worse by more than 0.1 % in "
        f"{fit['cost_worse_than_peer_by_0.1pct']} (mirror solutions of the abduction a side view cannot see).\n\n"
    )
    notes += (
        f"Marker detection at 512x512: {det['frames_per_s']:.0f} frames/s ({det['speedup_vs_peer']:.1f}x the "
        "whole-frame scikit-image peer, same centroids). Angle errors are against the true joint angles of the "
        "rendered postures; the plane method's own geometric error (abduction out of the flexion plane, joint "
        "axes not quite parallel) is part of them. Side views: thumb, index, little; the middle and ring "
        "fingers are seen tilted 40 degrees toward the back of the hand (their neighbours hide them from the "
        "side), so they lose markers while flexing (measured_fraction). Held-out: natural postures for 2 new "
        "flexion cycles per finger, error on the driven finger's observed DOF (MCP, PIP, DIP of I-L; MCP, IP "
        f"of the thumb); {len(pairs)} within-finger pairs (cross-finger pairs are never seen in one frame). "
        "No hard-coded figures: every number is measured by this script."
    )
    write_results("mocap", rows, title="Rendered marker motion capture (paper 2.4)", notes=notes,
                  extra={"angle_errors": angle_table, "end_to_end": chain_table})
    for r in rows + angle_table + chain_table:
        print(r)


if __name__ == "__main__":
    main()
