"""Synthetic subjects and recordings for fitting (no recorded capture ships).

- `sample_dynamics`: a random "subject" around a reference `Dynamics` (log-normal springs and
  gains, perturbed coupling slopes).
- `sample_postures`: natural postures under random direct inputs (dense or sparse), with
  Gaussian angle noise: data for `fit_dynamics` with known inputs.
- `flexion_cycles`: the paper's recording protocol (§2.4): flex/extension cycles of 10 to 30
  frames, one finger at a time, the inputs on that finger ramping up and down with a little
  scatter; the ground truth that the motion-capture renderer draws.

All draw from a `jax.random` key and return NumPy-free JAX arrays (float of the `Dynamics`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from jaxhand._numbers import is_real_number
from jaxhand.dynamics import Dynamics, coupling_pairs
from jaxhand.equilibrium import natural_posture
from jaxhand.limits import JointLimits
from jaxhand.skeleton import DOF_AXIS, DOF_NAMES, FINGERS, N_DOF

# The DOF each finger's flexors drive in a flex/extension cycle. The CMCs of the fingers are
# left passive (they follow through the couplings); the thumb flexes at all three joints.
FLEXION_DOF: dict[str, tuple[str, ...]] = {
    "T": ("T1x", "T2x", "T3x"),
    **{f: (f"{f}2x", f"{f}3x", f"{f}4x") for f in "IMRL"},
}


def sample_dynamics(
    dyn: Dynamics,
    key: PRNGKeyArray,
    *,
    spread: float = 0.2,
    slope_spread: float = 0.1,
) -> Dynamics:
    """A random subject around `dyn`.

    **Arguments:**

    - `dyn`: the reference `Dynamics`; its rows of A must each couple two DOF.
    - `key`: a `jax.random` key.
    - `spread`: standard deviation of ``log K`` and ``log W`` about the reference.
    - `slope_spread`: standard deviation of the angle of each coupling line [rad].

    **Returns:** a `Dynamics` with the same pairs, rows of A still unit normals.
    """
    _check_dynamics(dyn)
    _check_settings(spread=spread, slope_spread=slope_spread)
    k1, k2, k3 = jax.random.split(key, 3)
    m = dyn.n_couplings
    dtype = dyn.stiffness.dtype
    stiffness = dyn.stiffness * jnp.exp(spread * jax.random.normal(k1, (N_DOF,), dtype))
    gains = dyn.gains * jnp.exp(spread * jax.random.normal(k2, (m,), dtype))
    a_idx, b_idx = coupling_pairs(dyn)
    rows = jnp.asarray(dyn.coupling)
    phi = jnp.arctan2(-rows[jnp.arange(m), a_idx], rows[jnp.arange(m), b_idx])
    phi = phi + slope_spread * jax.random.normal(k3, (m,), dtype)
    coupling = jnp.zeros_like(rows).at[jnp.arange(m), a_idx].set(-jnp.sin(phi)).at[jnp.arange(m), b_idx].set(jnp.cos(phi))
    # keep Θ's scale: a non-unit reference row's squared norm moves into the gain
    gains = gains * jnp.sum(rows**2, axis=1)
    return Dynamics(stiffness, coupling, gains, dyn.offset, pair_names=dyn.pair_names, rest=dyn.rest)


def _check_dynamics(dyn) -> None:
    if not isinstance(dyn, Dynamics):
        raise ValueError(f"dyn: expected a jaxhand Dynamics, got {type(dyn).__name__}")


def _check_settings(**values: float) -> None:
    """Each setting a finite number >= 0 (a NaN one made every angle NaN, silently)."""
    for name, v in values.items():
        if not is_real_number(v) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name}: expected a finite number >= 0, got {v!r}")


def sample_postures(
    dyn: Dynamics,
    n: int,
    key: PRNGKeyArray,
    *,
    tau_scale: float = 1.0,
    noise_deg: float = 0.0,
    density: float = 1.0,
    limits: JointLimits | None = None,
) -> tuple[Float[Array, "n 25"], Float[Array, "n 25"], Float[Array, "n 25"]]:
    """Natural postures under random direct inputs, with angle noise.

    Each input is ``τ̂_j = tau_scale · K_j · u`` with ``u`` uniform in [−0.5, 1] for flexion
    (x) DOF and in [−1, 1] for abduction (z) DOF, so that an input bends its joint by up to
    about one radian whatever the stiffness; with ``density < 1`` each input is nonzero with
    that probability (sparse inputs, as in the paper's "one or a few driven joints").

    **Arguments:**

    - `dyn`: the subject's `Dynamics` (the ground truth).
    - `n`: number of postures.
    - `key`: a `jax.random` key.
    - `tau_scale`: scale of the inputs (see above).
    - `noise_deg`: standard deviation of the Gaussian noise added to every angle [degrees].
    - `density`: probability that a DOF's input is nonzero, in (0, 1].
    - `limits`: optional `JointLimits` for the postures (then box-constrained equilibria).

    **Returns:** ``(tau_hat, theta_observed, theta_true)``, each (n, 25): inputs [N·m],
    noisy angles [rad], noise-free angles [rad].
    """
    _check_dynamics(dyn)
    if n < 1:
        raise ValueError(f"n: expected a positive number of postures, got {n}")
    if not 0.0 < density <= 1.0:
        raise ValueError(f"density: expected a value in (0, 1], got {density}")
    _check_settings(tau_scale=tau_scale, noise_deg=noise_deg)
    dtype = dyn.stiffness.dtype
    k_u, k_on, k_noise = jax.random.split(key, 3)
    is_x = jnp.asarray([ax == "x" for ax in DOF_AXIS])
    u = jax.random.uniform(k_u, (n, N_DOF), dtype)
    u = jnp.where(is_x, -0.5 + 1.5 * u, -1.0 + 2.0 * u)
    if density < 1.0:
        u = jnp.where(jax.random.bernoulli(k_on, density, (n, N_DOF)), u, 0.0)
    tau_hat = tau_scale * dyn.stiffness * u
    theta_true = natural_posture(dyn, tau_hat, limits=limits)
    noise = jnp.deg2rad(noise_deg) * jax.random.normal(k_noise, (n, N_DOF), dtype)
    return tau_hat, theta_true + noise, theta_true


class FlexionSession(eqx.Module):
    """Flex/extension cycles, one finger at a time (the paper's capture protocol).

    **Fields** (N = total number of frames):

    - `tau_hat`: (N, 25) the direct inputs of each frame [N·m].
    - `theta`: (N, 25) observed angles, the truth plus angle noise [rad].
    - `theta_true`: (N, 25) the natural postures [rad].
    - `finger`: (N,) index into `jaxhand.skeleton.FINGERS` of the finger driven.
    - `cycle`: (N,) index of the cycle (over the whole session).
    - `phase`: (N,) position within the cycle, 0 (open) → 0.5 (most flexed) → 1 (open).
    """

    tau_hat: Float[Array, "N 25"]
    theta: Float[Array, "N 25"]
    theta_true: Float[Array, "N 25"]
    finger: Int[Array, " N"]
    cycle: Int[Array, " N"]
    phase: Float[Array, " N"]

    @property
    def n_frames(self) -> int:
        return int(self.theta.shape[0])


def flexion_cycles(
    dyn: Dynamics,
    n_cycles: int,
    frames_per_cycle: int | tuple[int, int],
    key: PRNGKeyArray,
    *,
    fingers: Sequence[str] = FINGERS,
    amplitude: float = 1.0,
    scatter: float = 0.15,
    noise_deg: float = 0.5,
    limits: JointLimits | None = None,
) -> FlexionSession:
    """Flex/extension cycles of each finger in turn, with realistic scatter.

    In each cycle the flexion inputs of one finger (`FLEXION_DOF`) ramp up and down as
    ``sin(π·phase)``; each DOF's peak is ``amplitude · K_j · U(0.4, 1)`` (about `amplitude`
    radians on an isolated joint, differing from cycle to cycle), every frame's inputs jitter by
    a relative `scatter`, and the finger's abduction gets a small random input of the same
    relative size, so the postures are not one curve. Angle noise models the measurement.

    **Arguments:**

    - `dyn`: the subject's `Dynamics`.
    - `n_cycles`: cycles per finger.
    - `frames_per_cycle`: frames in a cycle, in [10, 30] as in the paper; or a ``(lo, hi)``
      range within [10, 30] to draw each cycle's count from.
    - `key`: a `jax.random` key.
    - `fingers`: the fingers to record, letters of ``T I M R L``, in order.
    - `amplitude`: typical peak flexion [rad].
    - `scatter`: relative jitter of the inputs.
    - `noise_deg`: angle noise [degrees].
    - `limits`: optional `JointLimits` (box-constrained postures).

    **Returns:** a `FlexionSession`.
    """
    _check_dynamics(dyn)
    if n_cycles < 1:
        raise ValueError(f"n_cycles: expected at least 1, got {n_cycles}")
    lo, hi = (frames_per_cycle, frames_per_cycle) if np.isscalar(frames_per_cycle) else tuple(frames_per_cycle)
    if not (10 <= lo <= hi <= 30):
        raise ValueError(f"frames_per_cycle: expected a count (or range) within [10, 30], got {frames_per_cycle!r}")
    for f in fingers:
        if f not in FINGERS:
            raise ValueError(f"fingers: unknown finger {f!r}; expected letters of {FINGERS}")
    _check_settings(amplitude=amplitude, scatter=scatter, noise_deg=noise_deg)
    dtype = dyn.stiffness.dtype
    rng = np.random.default_rng(np.asarray(jax.random.randint(key, (), 0, 2**31 - 1)).item())
    stiffness = np.asarray(dyn.stiffness)
    taus, finger_idx, cycle_idx, phases = [], [], [], []
    c = 0
    for f in fingers:
        driven = [DOF_NAMES.index(d) for d in FLEXION_DOF[f]]
        abd = [DOF_NAMES.index(d) for d in DOF_NAMES if d[0] == f and d.endswith("z")]
        for _ in range(n_cycles):
            # np.isscalar above does not narrow `frames_per_cycle` (int or pair) for pyright; lo, hi are ints
            frames = int(rng.integers(lo, hi + 1))  # pyright: ignore[reportCallIssue]
            phase = np.linspace(0.0, 1.0, frames)
            ramp = np.sin(np.pi * phase)
            tau = np.zeros((frames, N_DOF))
            peak = amplitude * stiffness[driven] * rng.uniform(0.4, 1.0, len(driven))
            tau[:, driven] = ramp[:, None] * peak * (1.0 + scatter * rng.standard_normal((frames, len(driven))))
            if abd:
                tau[:, abd] = amplitude * stiffness[abd] * scatter * 0.5 * rng.standard_normal((frames, len(abd)))
            taus.append(tau)
            finger_idx.append(np.full(frames, FINGERS.index(f)))
            cycle_idx.append(np.full(frames, c))
            phases.append(phase)
            c += 1
    tau_hat = jnp.asarray(np.concatenate(taus), dtype)
    theta_true = natural_posture(dyn, tau_hat, limits=limits)
    noise = np.deg2rad(noise_deg) * rng.standard_normal(theta_true.shape)
    return FlexionSession(
        tau_hat=tau_hat,
        theta=theta_true + jnp.asarray(noise, dtype),
        theta_true=theta_true,
        finger=jnp.asarray(np.concatenate(finger_idx)),
        cycle=jnp.asarray(np.concatenate(cycle_idx)),
        phase=jnp.asarray(np.concatenate(phases), dtype),
    )
