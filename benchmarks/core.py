"""Core model throughput: `natural_posture` and `forward_kinematics` against NumPy (issue 2).

Peers, in the same run and float32:
- natural_posture vs a per-posture ``np.linalg.solve`` loop, NumPy's batched solve, and the
  memory floor (NumPy copying the input array once);
- natural_posture's derivative (one JVP in the stiffness) vs JAX's own rules through a
  Cholesky solve of the same system (``jax.scipy.linalg.cho_solve``);
- forward_kinematics vs a vectorised NumPy implementation (batched over postures, joint by joint).

Run: ``python benchmarks/core.py`` (writes benchmarks/results/core.json and core.md).
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import best_time, block, write_results  # noqa: E402

import jaxhand as jh  # noqa: E402
from jaxhand.skeleton import DOF_AXIS, DOF_JOINT, PARENTS, TIP_PARENTS  # noqa: E402


def numpy_fk(offsets, rest, tips_local, theta, abd_sign=1.0):
    """Vectorised NumPy forward kinematics over a batch (B, 25) -> (B, 20, 4, 4), (B, 5, 3)."""
    b = theta.shape[0]
    n = len(PARENTS)
    flex = np.zeros((b, n), theta.dtype)
    abd = np.zeros((b, n), theta.dtype)
    for i, (j, axis) in enumerate(zip(DOF_JOINT, DOF_AXIS)):
        (flex if axis == "x" else abd)[:, j] = theta[:, i] * (1.0 if axis == "x" else abd_sign)
    cx, sx, cz, sz = np.cos(flex), np.sin(flex), np.cos(abd), np.sin(abd)
    r = np.zeros((b, n, 3, 3), theta.dtype)
    r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = cz, -sz * cx, sz * sx
    r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = sz, cz * cx, -cz * sx
    r[..., 2, 1], r[..., 2, 2] = sx, cx
    local = np.einsum("jab,njbc->njac", rest, r)
    world_r = np.empty_like(local)
    world_t = np.empty((b, n, 3), theta.dtype)
    for j, p in enumerate(PARENTS):
        if p < 0:
            world_r[:, j], world_t[:, j] = local[:, j], offsets[j]
        else:
            world_r[:, j] = world_r[:, p] @ local[:, j]
            world_t[:, j] = np.einsum("nab,b->na", world_r[:, p], offsets[j]) + world_t[:, p]
    tp = list(TIP_PARENTS)
    tips = np.einsum("njab,jb->nja", world_r[:, tp], tips_local) + world_t[:, tp]
    out = np.zeros((b, n, 4, 4), theta.dtype)
    out[..., :3, :3], out[..., :3, 3], out[..., 3, 3] = world_r, world_t, 1.0
    return out, tips


def interleaved_best(fns: dict, *, rounds: int, min_time: float) -> dict:
    """Best time per call of each of `fns` (each blocks on its result), calling them in turn in
    every round; each gets as many calls per timing as make it last `min_time`."""
    numbers = {}
    for name, fn in fns.items():
        n = 1
        while True:
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            if time.perf_counter() - t0 >= min_time or n >= 1 << 16:
                break
            n *= 2
        numbers[name] = n
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(rounds):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(numbers[name]):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / numbers[name])
    return best


def main() -> None:
    dtype = jnp.float32
    dyn = jh.default_dynamics(dtype)
    h = np.asarray(dyn.hessian(), np.float32)
    rng = np.random.default_rng(0)
    rows = []

    solve = jax.jit(jh.natural_posture)
    for batch in (1, 1000, 100_000):
        tau_np = rng.normal(size=(batch, 25)).astype(np.float32)
        tau = jnp.asarray(tau_np)
        t0 = time.perf_counter()
        block(solve(dyn, tau))
        compile_s = time.perf_counter() - t0
        t_jax = best_time(lambda: block(solve(dyn, tau)), repeat=7, min_time=0.05)
        t_copy = best_time(lambda: tau_np.copy(), repeat=7, min_time=0.05)
        t_batched = best_time(lambda: np.linalg.solve(h, tau_np.T), repeat=5, min_time=0.05)
        t_stacked = best_time(lambda: np.linalg.solve(np.broadcast_to(h, (batch, 25, 25)), tau_np[..., None]), repeat=3)
        loop_n = min(batch, 2000)
        t_loop = best_time(lambda: [np.linalg.solve(h, tau_np[i]) for i in range(loop_n)], repeat=3) * batch / loop_n
        rows.append(
            {
                "function": "natural_posture",
                "batch": batch,
                "compile_s": compile_s,
                "jax_s": t_jax,
                "postures_per_s": batch / t_jax,
                "numpy_copy_s": t_copy,
                "x_of_copy_time": t_jax / t_copy,
                "numpy_batched_solve_s": t_batched,
                "speedup_vs_batched_solve": t_batched / t_jax,
                "numpy_stacked_solve_s": t_stacked,
                "speedup_vs_stacked_solve": t_stacked / t_jax,
                "numpy_loop_s": t_loop,
                "speedup_vs_loop": t_loop / t_jax,
            }
        )
        print(rows[-1], flush=True)

    # the derivative: one JVP (a stiffness tangent) of 1e5 postures
    batch = 100_000
    tau = jnp.asarray(rng.normal(size=(batch, 25)).astype(np.float32))
    dk = jnp.asarray(rng.normal(size=25).astype(np.float32))

    def ours(k):
        return jh.natural_posture(eqx.tree_at(lambda d: d.stiffness, dyn, k), tau)

    def generic(k):
        hk = jnp.diag(k) + dyn.coupling.T @ (dyn.gains[:, None] * dyn.coupling)
        rhs = tau + dyn.coupling.T @ (dyn.gains * dyn.offset) + k * dyn.rest
        return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(hk), True), rhs.T).T

    jvps = {name: jax.jit(lambda k, t, f=f: jax.jvp(f, (k,), (t,))[1]) for name, f in (("ours", ours), ("generic", generic))}
    compile_s = {}
    for name, f in jvps.items():
        t0 = time.perf_counter()
        block(f(dyn.stiffness, dk))
        compile_s[name] = time.perf_counter() - t0
    err = float(jnp.max(jnp.abs(jvps["ours"](dyn.stiffness, dk) - jvps["generic"](dyn.stiffness, dk))))
    # the two timed in turn, one call of each per round, so that a shared machine's load hits both alike
    best = interleaved_best({name: (lambda f=f: block(f(dyn.stiffness, dk))) for name, f in jvps.items()}, rounds=9, min_time=0.05)
    rows.append(
        {
            "function": "natural_posture JVP (stiffness)",
            "batch": batch,
            "compile_s": compile_s["ours"],
            "jax_s": best["ours"],
            "postures_per_s": batch / best["ours"],
            "jax_autodiff_cho_solve_s": best["generic"],
            "speedup_vs_autodiff_cho_solve": best["generic"] / best["ours"],
            "max_abs_diff_rad": err,
        }
    )
    print(rows[-1], flush=True)

    skel = jax.tree_util.tree_map(lambda a: a.astype(dtype), jh.default_skeleton())
    off, rest, tipl = (np.asarray(a) for a in (skel.offsets, skel.rest_rotations, skel.tip_offsets))
    fk = jax.jit(lambda s, t: (lambda k: (k.transforms, k.tips))(jh.forward_kinematics(s, t)))
    for batch in (1, 10_000):
        theta_np = rng.uniform(-1, 1, (batch, 25)).astype(np.float32)
        theta = jnp.asarray(theta_np)
        t0 = time.perf_counter()
        block(fk(skel, theta))
        compile_s = time.perf_counter() - t0
        t_jax = best_time(lambda: block(fk(skel, theta)), repeat=7, min_time=0.05)
        t_np = best_time(lambda: numpy_fk(off, rest, tipl, theta_np), repeat=5, min_time=0.05)
        ref_t, ref_tips = numpy_fk(off, rest, tipl, theta_np)
        err = float(np.abs(np.asarray(fk(skel, theta)[1]) - ref_tips).max())
        rows.append(
            {
                "function": "forward_kinematics",
                "batch": batch,
                "compile_s": compile_s,
                "jax_s": t_jax,
                "postures_per_s": batch / t_jax,
                "numpy_fk_s": t_np,
                "speedup_vs_numpy_fk": t_np / t_jax,
                "max_abs_diff_m": err,
            }
        )
        print(rows[-1], flush=True)

    big = next(r for r in rows if r["function"] == "natural_posture" and r["batch"] == 100_000)
    fk_big = next(r for r in rows if r["function"] == "forward_kinematics" and r["batch"] == 10_000)
    targets = {
        "natural_posture_1e5_within_3x_copy": big["x_of_copy_time"] <= 3.0,
        "natural_posture_1e5_4x_batched_solve": big["speedup_vs_batched_solve"] >= 4.0,
        "natural_posture_1e5_200x_loop": big["speedup_vs_loop"] >= 200.0,
        "forward_kinematics_1e4_5x_numpy": fk_big["speedup_vs_numpy_fk"] >= 5.0,
    }
    notes = (
        "float32. natural_posture factors K + AᵀWA once per call (Cholesky) and applies its inverse to the batch in one fused pass of multiply-adds "
        "(jaxhand.equilibrium._rows_times). 'numpy_batched_solve' = np.linalg.solve(H, tau.T) (one factorisation, "
        "many right-hand sides); 'numpy_stacked_solve' = np.linalg.solve on a (batch, 25, 25) stack; the loop is "
        "timed on up to 2000 postures and scaled. Targets: " + ", ".join(f"{k}: {'met' if v else 'NOT met'}" for k, v in targets.items())
    )
    jvp = next(r for r in rows if r["function"].startswith("natural_posture JVP"))
    notes += (
        f". The JVP row: one forward-mode derivative in K of 1e5 postures through natural_posture's structured rule, "
        f"{jvp['speedup_vs_autodiff_cho_solve']:.1f}x JAX's own rules through cho_solve of the same system. "
        f"Load average during the run: {os.getloadavg()} (a shared 2-core machine)"
    )
    write_results(
        "core",
        rows,
        title="Core model throughput (natural_posture, forward_kinematics) vs NumPy",
        notes=notes,
        extra={"targets": targets, "load_average": os.getloadavg()},
    )


if __name__ == "__main__":
    main()
