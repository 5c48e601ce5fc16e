"""fit_dynamics against scipy.optimize.least_squares, and eq. 8 against inverse-variance weights.

1. Wall time to convergence of `fit_dynamics` (optimistix Levenberg–Marquardt, forward-mode
   Jacobian through the posture solve) against `scipy.optimize.least_squares` with its default
   2-point finite-difference Jacobian on the same residuals and data, in the same run. The
   fairest peer evaluates the *jitted JAX residual* (converted to NumPy) inside scipy's own
   finite differences; a pure-NumPy residual is reported as well. Both must reach the same loss
   within 1%. Compile time is reported apart (first call minus a warm call).
2. "paper" (eq. 8 as printed) against "inverse_variance" weights: `estimate_coupling` on
   flex/extension sessions of synthetic subjects, then natural postures for held-out inputs
   (RMS degrees against the truth), with the subject's true K so that only the couplings
   differ; the overall gain scale, which eq. 8 leaves open, is either 1 or the best on the
   training session. Last, `fit_dynamics` refits K and W on the session from each estimate.

Subjects are drawn around the hand-set energy (`REFERENCE`). Run: ``python benchmarks/fit.py``
(CPU; float64).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import lineax as lx  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
import scipy.optimize  # noqa: E402

from benchmarks._common import best_time, block, timed, write_results  # noqa: E402
from jaxhand.dynamics import Dynamics, handset_dynamics  # noqa: E402
from jaxhand.equilibrium import natural_posture  # noqa: E402
from jaxhand.fitting.coupling import estimate_coupling  # noqa: E402
from jaxhand.fitting.fit import PostureData, fit_dynamics  # noqa: E402
from jaxhand.fitting.parametrisation import DynamicsParametrisation  # noqa: E402
from jaxhand.fitting.posture_data import posture_residuals  # noqa: E402
from jaxhand.fitting.synthetic import flexion_cycles, sample_dynamics, sample_postures  # noqa: E402

N_POSTURES = 200
NOISE_DEG = 2.0
# The energy the subjects are drawn around and the fits start from: the paper's hand-set one,
# on which these figures were first published. (Around the calibrated default, whose springs
# span 0.01-20 N·m/rad, the same 200 postures leave some of K and W undetermined and the
# fit takes about 480 Levenberg-Marquardt steps, beyond fit_dynamics' default 256.)
REFERENCE = handset_dynamics


def speed_rows(repeat: int) -> tuple[list[dict], dict]:
    ref = REFERENCE()
    truth = sample_dynamics(ref, jax.random.key(1), slope_spread=0.0)
    tau, theta, _ = sample_postures(truth, N_POSTURES, jax.random.key(2), noise_deg=NOISE_DEG)
    data = PostureData(tau, theta)

    # optimistix
    first, t_first = timed(lambda: block(fit_dynamics(ref, data)))
    run = best_time(lambda: block(fit_dynamics(ref, data)), repeat=repeat)
    ours = fit_dynamics(ref, data)
    loss_ours = float(ours.loss)

    # the same residual vector, as scipy sees it
    param = DynamicsParametrisation.create(ref)
    res_jit = jax.jit(lambda y: posture_residuals(param.unpack(y, ref), data).reshape(-1))
    y0 = np.asarray(param.pack(ref))
    res_jit(jnp.asarray(y0)).block_until_ready()

    def res_np_from_jax(y):
        return np.asarray(res_jit(jnp.asarray(y)))

    tau_np, theta_np, mask_np = (np.asarray(x) for x in (data.tau_hat, data.theta, data.observed_mask))
    a_np, c_np, rest_np = (np.asarray(x) for x in (ref.coupling, ref.offset, ref.rest))

    def res_numpy(y):
        # (K + AᵀWA) θ = τ̂ + AᵀWc + Kθ₀ (`Dynamics.rhs`; the fit moves K and W only)
        k, w = np.exp(y[:25]), np.exp(y[25:])
        h = np.diag(k) + a_np.T @ (w[:, None] * a_np)
        pred = np.linalg.solve(h, (tau_np + a_np.T @ (w * c_np) + k * rest_np).T).T
        return np.where(mask_np, pred - theta_np, 0.0).ravel()

    assert np.allclose(res_numpy(y0), res_np_from_jax(y0), atol=1e-12)

    rows = [
        {
            "method": "fit_dynamics (optimistix LM, jacfwd)",
            "residual": "JAX (jit)",
            "run_s": run,
            "compile_s": max(t_first - run, 0.0),
            "loss": loss_ours,
            "steps": int(ours.n_steps),
            "residual_evals": None,
            "speedup_vs_this": 1.0,
        }
    ]
    loose = fit_dynamics(ref, data, rtol=1e-6, atol=1e-6)
    block(loose)
    run_loose = best_time(lambda: block(fit_dynamics(ref, data, rtol=1e-6, atol=1e-6)), repeat=repeat)
    rows.append(
        {
            "method": "fit_dynamics, rtol=atol=1e-6",
            "residual": "JAX (jit)",
            "run_s": run_loose,
            "compile_s": None,
            "loss": float(loose.loss),
            "steps": int(loose.n_steps),
            "residual_evals": None,
            "speedup_vs_this": run_loose / run,
        }
    )
    peers = [
        ("scipy least_squares trf, 2-point FD", "jitted JAX -> NumPy", res_np_from_jax, "trf"),
        ("scipy least_squares lm (MINPACK), 2-point FD", "jitted JAX -> NumPy", res_np_from_jax, "lm"),
        ("scipy least_squares trf, 2-point FD", "NumPy", res_numpy, "trf"),
    ]
    for label, residual, f, method in peers:
        sol = scipy.optimize.least_squares(f, y0, method=method)
        t = best_time(lambda f=f, method=method: scipy.optimize.least_squares(f, y0, method=method), repeat=repeat)
        rows.append(
            {
                "method": label,
                "residual": residual,
                "run_s": t,
                "compile_s": None,
                "loss": float(sol.cost),
                "steps": None if sol.njev is None else int(sol.njev),
                "residual_evals": int(sol.nfev),
                "speedup_vs_this": t / run,
            }
        )
    extra = {
        "losses_within_1pct": all(abs(r["loss"] / loss_ours - 1) < 0.01 for r in rows),
        "fairest_peer_speedup": rows[2]["speedup_vs_this"],
        "fastest_peer_speedup": min(r["speedup_vs_this"] for r in rows[2:]),
        "target_5x_met_vs_fairest_peer": rows[2]["speedup_vs_this"] >= 5.0,
        "target_5x_met_vs_every_peer": min(r["speedup_vs_this"] for r in rows[2:]) >= 5.0,
        "load_average": os.getloadavg(),
        "problem": f"{N_POSTURES} postures x 25 angles, {NOISE_DEG} deg noise, known inputs; K and W fitted ({param.n_params} parameters)",
    }
    # The same fit with optimistix's Gauss-Newton (no damping): fewer steps on this nearly
    # linear problem. Appended after the peers so the ratios above stay against the default.
    gn_solver = optx.GaussNewton(rtol=1e-10, atol=1e-10, linear_solver=lx.Normal(lx.Cholesky()))
    gn = fit_dynamics(ref, data, solver=gn_solver)
    block(gn)
    run_gn = best_time(lambda: block(fit_dynamics(ref, data, solver=gn_solver)), repeat=repeat)
    rows.append(
        {
            "method": "fit_dynamics, solver=optx.GaussNewton",
            "residual": "JAX (jit)",
            "run_s": run_gn,
            "compile_s": None,
            "loss": float(gn.loss),
            "steps": int(gn.n_steps),
            "residual_evals": None,
            "speedup_vs_this": run_gn / run,
        }
    )
    extra["gauss_newton_speedup_vs_fairest_peer"] = rows[2]["run_s"] / run_gn
    extra["losses_within_1pct"] = all(abs(r["loss"] / loss_ours - 1) < 0.01 for r in rows)
    return rows, extra


def _rms_deg(a, b) -> float:
    return float(np.rad2deg(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2))))


def weighting_rows(n_subjects: int) -> tuple[list[dict], dict]:
    ref = REFERENCE()
    scales = np.geomspace(1e-2, 1e4, 61)
    results: dict[tuple[str, str], list[tuple[float, float]]] = {}
    best_scale: dict[str, list[float]] = {"paper": [], "inverse_variance": []}
    statuses: dict[str, list[str]] = {}
    for s in range(n_subjects):
        truth = sample_dynamics(ref, jax.random.key(100 + s), slope_spread=0.05)
        session = flexion_cycles(truth, 3, (10, 30), jax.random.key(200 + s), noise_deg=0.5)
        held = flexion_cycles(truth, 2, (10, 30), jax.random.key(400 + s), noise_deg=0.0)  # new cycles
        tau_test, _, theta_test = sample_postures(truth, N_POSTURES, jax.random.key(300 + s))

        def score(dyn):
            return (
                _rms_deg(natural_posture(dyn, held.tau_hat), held.theta_true),
                _rms_deg(natural_posture(dyn, tau_test), theta_test),
            )

        results.setdefault(("(truth)", "-"), []).append(score(truth))
        for weighting in ("paper", "inverse_variance"):
            est = estimate_coupling(session.theta, truth.pair_names, weighting)
            results.setdefault((weighting, "scale 1, true K"), []).append(score(est.to_dynamics(truth.stiffness)))
            train = [_rms_deg(natural_posture(est.to_dynamics(truth.stiffness, gain_scale=g), session.tau_hat), session.theta) for g in scales]
            g = float(scales[int(np.argmin(train))])
            best_scale[weighting].append(g)
            results.setdefault((weighting, "best scale on session, true K"), []).append(score(est.to_dynamics(truth.stiffness, gain_scale=g)))
            # end to end: K (from the reference) and W refitted on the session, A from the estimate
            init = Dynamics(ref.stiffness, est.coupling, est.gains * g, est.offset, est.pair_names)
            fitted = fit_dynamics(init, PostureData(session.tau_hat, session.theta))
            statuses.setdefault(weighting, []).append(fitted.status)
            results.setdefault((weighting, "then fit_dynamics K, W on session"), []).append(score(fitted.dynamics))
    rows = [
        {
            "weighting": w,
            "gains": how,
            "heldout_cycles_rms_deg_median": float(np.median([v[0] for v in vals])),
            "heldout_random_inputs_rms_deg_median": float(np.median([v[1] for v in vals])),
            "heldout_random_inputs_rms_deg_max": float(np.max([v[1] for v in vals])),
            "subjects": len(vals),
        }
        for (w, how), vals in results.items()
    ]
    by = {(r["weighting"], r["gains"]): r for r in rows}
    cmp = {}
    for how in ("scale 1, true K", "best scale on session, true K", "then fit_dynamics K, W on session"):
        p, i = by[("paper", how)], by[("inverse_variance", how)]
        def better(key, p=p, i=i):
            if abs(i[key] - p[key]) <= 1e-3 * max(abs(p[key]), 1e-12):
                return "tie"
            return "inverse_variance" if i[key] < p[key] else "paper"

        cmp[how] = {"cycles": better("heldout_cycles_rms_deg_median"), "random_inputs": better("heldout_random_inputs_rms_deg_median")}
    extra = {
        "better_weighting": cmp,
        "best_gain_scale_median": {k: float(np.median(v)) for k, v in best_scale.items()},
        "refit_status": statuses,
        "weighting_protocol": (
            f"{n_subjects} synthetic subjects; per subject a session of 3 flex/extension cycles per finger "
            "(10-30 frames, 0.5 deg noise) to estimate the couplings; held out: 2 new cycles per finger and 200 "
            "natural postures under random inputs (RMS deg against the truth)"
        ),
    }
    return rows, extra


def main() -> None:
    quick = os.environ.get("BENCH_QUICK") == "1"
    speed, speed_extra = speed_rows(repeat=2 if quick else 30)
    weights, weight_extra = weighting_rows(2 if quick else 5)
    notes = (
        f"Problem: {speed_extra['problem']}. Run times are the best of several warm calls; compile_s is "
        "the first call minus a warm call. The fairest peer is scipy's default (trf, 2-point finite "
        "differences) on the jitted JAX residual converted to NumPy; 'steps' of scipy rows are its "
        "Jacobian evaluations. speedup_vs_this = peer time / fit_dynamics time (default tolerances rtol=atol=1e-10, \
first row); the second row is ours with looser tolerances, for reference. With every angle observed and known "
        "inputs, fit_dynamics hands the solver an equivalent compressed residual (a thin QR of the (n, 51) data: the same "
        "loss, JᵀJ and Jᵀr at every parameter value, so the same steps); scipy is given the full (n x 25) residual, as a "
        "user would write it.\n\n"
        f"Same loss within 1%: {speed_extra['losses_within_1pct']}. Speed-up against the fairest peer "
        f"{speed_extra['fairest_peer_speedup']:.1f}x, against the fastest peer {speed_extra['fastest_peer_speedup']:.1f}x; "
        f"target >= 5x met against the fairest peer (scipy's default trf): {speed_extra['target_5x_met_vs_fairest_peer']}, "
        f"against every peer (incl. MINPACK lm, which stops after 5 Jacobians): {speed_extra['target_5x_met_vs_every_peer']}. "
        f"With solver=optx.GaussNewton the same fit is {speed_extra['gauss_newton_speedup_vs_fairest_peer']:.1f}x the fairest peer (last row). "
        "LM's step count is sensitive to rounding-level changes of the data on this problem (10 or 19 steps "
        "to the same loss were both seen). "
        "Timings on a shared 2-core machine (load average in the JSON); ratios come from one run.\n\n"
        "## Weighting: eq. 8 as printed vs inverse variance\n\n"
        + __import__("benchmarks._common", fromlist=["markdown_table"]).markdown_table(weights)
        + f"\n{weight_extra['weighting_protocol']}. Which reproduces held-out postures better, per way of setting "
        f"the gains: {weight_extra['better_weighting']}; median best gain scale {weight_extra['best_gain_scale_median']}. "
        "The fitted lines of a one-finger-at-a-time session are not the rows of A (a passive joint's spring "
        "pulls the data line towards its own axis), so even the best weights leave an error; the "
        "end-to-end fit (K and W refitted on the same session) removes most of it on held-out cycles, but a "
        "session that drives flexion one finger at a time leaves the springs of unexcited DOF (thumb and "
        "finger abduction, index/middle CMC) undetermined, so random inputs on those DOF can be far off "
        "(see the max column); the refits say so (FitResult.status per weighting: "
        + str({k: {v: st.count(v) for v in sorted(set(st))} for k, st in weight_extra["refit_status"].items()})
        + "; the identifiability report finds the Jacobian rank-deficient and lists the undetermined stiffnesses)."
    )
    write_results(
        "fit",
        speed,
        title="fit_dynamics vs scipy.optimize.least_squares (CPU, float64)",
        notes=notes,
        extra={"speed": speed_extra, "weighting": {"rows": weights, **weight_extra}},
    )
    print((Path(__file__).parent / "results" / "fit.md").read_text())


if __name__ == "__main__":
    main()
