"""The hand's dynamic model: a virtual spring per DOF and the inner-force energy (paper §2.1–2.2).

Springs: ``K (θ − θ₀) = τ`` with K diagonal (eq. 1; the springs' rest posture θ₀ is 0 in the
paper, and a real relaxed hand is slightly curled: a nonzero θ₀ makes the natural posture under
no input that relaxed hand). Inner energy: ``J = ½ ΘᵀWΘ`` with ``Θ = Aθ − c``
(eq. 2; ``c = 0`` is the paper, a nonzero ``c`` represents a fitted line with an intercept
exactly). Each row of A couples a pair of joints; W holds their gains. The inner force is
``τ_c = −∂J/∂θ = −AᵀW(Aθ − c)`` (eqs. 3–4).

**Units.** Angles in radians; direct inputs τ̂ in N·m, stiffness K in N·m/rad, gains W in
N·m/rad per unit of Θ (rows of A are unit normals of the coupling lines, so Θ is the angular
distance of a posture from each line, in radians). The default values are normalised so
that a unit input (1 N·m) on one DOF bends it by a plausible amount; only ratios matter for
postures (the scale gauge: multiplying K, W and τ̂ by one factor leaves every posture unchanged).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import check_finite, check_nonnegative, check_positive, check_trailing_shape
from .skeleton import DOF_NAMES, N_DOF, dof_index


class Dynamics(eqx.Module):
    """Springs and inner-force couplings of one hand.

    **Fields:**

    - `stiffness`: (25,) diagonal of K [N·m/rad], positive.
    - `coupling`: (m, 25) A; row k couples the DOF of `pair_names[k]`.
    - `gains`: (m,) diagonal of W, non-negative.
    - `offset`: (m,) c, the intercept of each coupling line (0 in the paper).
    - `pair_names`: static tuple of m ``(dof_a, dof_b)`` names, for reports and plots.
    - `rest`: (25,) θ₀, the springs' rest posture [rad] (default 0, the paper's model).
    """

    stiffness: Float[Array, "25"]
    coupling: Float[Array, "m 25"]
    gains: Float[Array, " m"]
    offset: Float[Array, " m"]
    pair_names: tuple[tuple[str, str], ...] = eqx.field(static=True)
    rest: Float[Array, "25"]

    def __init__(self, stiffness, coupling, gains, offset, pair_names=(), rest=None):
        self.stiffness = stiffness
        self.coupling = coupling
        self.gains = gains
        self.offset = offset
        self.pair_names = tuple(tuple(p) for p in pair_names)
        self.rest = jnp.zeros_like(jnp.asarray(stiffness)) if rest is None else rest

    def __check_init__(self):
        m = jnp.shape(self.coupling)[0] if jnp.ndim(self.coupling) == 2 else None
        if jnp.shape(self.stiffness) != (N_DOF,):
            raise ValueError(f"Dynamics.stiffness: expected shape ({N_DOF},), got {jnp.shape(self.stiffness)}")
        if jnp.ndim(self.coupling) != 2 or jnp.shape(self.coupling)[1] != N_DOF:
            raise ValueError(f"Dynamics.coupling: expected shape (m, {N_DOF}), got {jnp.shape(self.coupling)}")
        for name in ("gains", "offset"):
            if jnp.shape(getattr(self, name)) != (m,):
                raise ValueError(f"Dynamics.{name}: expected shape ({m},) to match coupling, got {jnp.shape(getattr(self, name))}")
        if jnp.shape(self.rest) != (N_DOF,):
            raise ValueError(f"Dynamics.rest: expected shape ({N_DOF},), got {jnp.shape(self.rest)}")
        if self.pair_names and len(self.pair_names) != m:
            raise ValueError(f"Dynamics.pair_names: expected {m} pairs, got {len(self.pair_names)}")

    @property
    def n_couplings(self) -> int:
        return int(jnp.shape(self.coupling)[0])

    def checked(self) -> Dynamics:
        """Self, with value checks that raise under jit too: stiffness > 0, gains >= 0, finite."""
        return eqx.tree_at(
            lambda d: (d.stiffness, d.coupling, d.gains, d.offset, d.rest),
            self,
            (
                check_positive("stiffness", self.stiffness),
                check_finite("coupling", self.coupling),
                check_nonnegative("gains", self.gains),
                check_finite("offset", self.offset),
                check_finite("rest", self.rest),
            ),
        )

    def hessian(self) -> Float[Array, "25 25"]:
        """``K + AᵀWA``, the (constant) Hessian of the total energy."""
        return jnp.diag(self.stiffness) + self.coupling.T @ (self.gains[:, None] * self.coupling)

    def rhs(self, tau_hat: Float[Array, "*batch 25"]) -> Float[Array, "*batch 25"]:
        """``τ̂ + AᵀWc + Kθ₀``: the right-hand side of eq. (7) (``τ̂`` alone in the paper)."""
        return tau_hat + (self.coupling.T @ (self.gains * self.offset) + self.stiffness * self.rest)


def inner_energy(dyn: Dynamics, theta: Float[Array, "*batch 25"]) -> Float[Array, "*batch"]:
    """``J = ½ ΘᵀWΘ`` with ``Θ = Aθ − c`` (eq. 2)."""
    check_trailing_shape("theta", theta, (N_DOF,))
    big_theta = theta @ dyn.coupling.T - dyn.offset
    return 0.5 * jnp.sum(dyn.gains * big_theta**2, axis=-1)


def inner_force(dyn: Dynamics, theta: Float[Array, "*batch 25"]) -> Float[Array, "*batch 25"]:
    """``τ_c = −∂J/∂θ = −AᵀW(Aθ − c)``, which is ``−AᵀWAθ`` for c = 0 (eqs. 3–4)."""
    check_trailing_shape("theta", theta, (N_DOF,))
    return -((theta @ dyn.coupling.T - dyn.offset) * dyn.gains) @ dyn.coupling


def spring_energy(dyn: Dynamics, theta: Float[Array, "*batch 25"]) -> Float[Array, "*batch"]:
    """``½ (θ − θ₀)ᵀK(θ − θ₀)``, the energy stored in the virtual springs."""
    return 0.5 * jnp.sum(dyn.stiffness * (theta - dyn.rest) ** 2, axis=-1)


def total_energy(dyn: Dynamics, theta: Float[Array, "*batch 25"], tau_hat: Float[Array, "*batch 25"] | None = None) -> Float[Array, "*batch"]:
    """``½(θ − θ₀)ᵀK(θ − θ₀) + J − τ̂ᵀθ``: the potential whose minimum is the natural posture (eq. 7)."""
    e = spring_energy(dyn, theta) + inner_energy(dyn, theta)
    if tau_hat is not None:
        e = e - jnp.sum(tau_hat * theta, axis=-1)
    return e


def coupling_pairs(dyn: Dynamics) -> tuple[np.ndarray, np.ndarray]:
    """The ``(dof_a, dof_b)`` indices of each row of A (two (m,) int arrays), from
    `Dynamics.pair_names` or, without names, from each row's two nonzero entries.

    **Raises:** `ValueError` for a row that does not couple exactly two DOF.
    """
    if dyn.pair_names:
        a = np.array([dof_index(p[0]) for p in dyn.pair_names], int)
        b = np.array([dof_index(p[1]) for p in dyn.pair_names], int)
        return a, b
    rows = np.asarray(dyn.coupling)
    a, b = [], []
    for k, row in enumerate(rows):
        nz = np.flatnonzero(row)
        if len(nz) != 2:
            raise ValueError(f"coupling row {k}: expected exactly two nonzero entries (a joint pair), got {len(nz)}")
        a.append(nz[0])
        b.append(nz[1])
    return np.array(a, int), np.array(b, int)


def coupling_row(dof_a: str, dof_b: str, slope: float) -> np.ndarray:
    """Row of A for the line ``θ_b = slope · θ_a``: its unit normal, so that ``Θ`` is the
    distance of a posture from the line in the (θ_a, θ_b) plane [rad]."""
    row = np.zeros(N_DOF)
    row[dof_index(dof_a)], row[dof_index(dof_b)] = -slope, 1.0
    return row / np.hypot(slope, 1.0)


# The default couplings: (dof_a, dof_b, slope of θ_b against θ_a, gain W [N·m/rad]), each with its
# source or reasoning. The gains are relative to the stiffnesses below.
_DEFAULT_COUPLINGS: list[tuple[str, str, float, float, str]] = [
    # DIP flexion follows PIP flexion at about 2/3 in unloaded motion (Rijpkema and Girard 1991,
    # "Computer animation of knowledge-based human grasping"); the strongest coupling of the hand.
    *[(f"{f}3x", f"{f}4x", 2.0 / 3.0, 6.0, "DIP = 2/3 PIP (Rijpkema & Girard 1991)") for f in "IMRL"],
    # Thumb IP flexion accompanies MCP flexion; unloaded ratios reported between about 0.5 and 1,
    # we take 1 with a moderate gain (the thumb is the most independent digit).
    ("T2x", "T3x", 1.0, 1.5, "thumb IP with MCP"),
    # Thumb CMC flexion with MCP flexion during opposition: weak.
    ("T1x", "T2x", 1.0, 0.4, "thumb CMC with MCP (opposition), weak"),
    # MCP flexion of neighbouring fingers: the fingers are least independent between ring and
    # little and most between index and middle (Häger-Ross and Schieber 2000, "Quantifying the
    # independence of human finger movements"); shared flexor tendons and the juncturae tendinum.
    ("I2x", "M2x", 1.0, 0.8, "index-middle MCP (enslaving, weakest pair)"),
    ("M2x", "R2x", 1.0, 1.5, "middle-ring MCP (enslaving)"),
    ("R2x", "L2x", 1.0, 3.0, "ring-little MCP (enslaving, strongest pair)"),
    # PIP follows MCP of the same finger loosely during a free flexion cycle (the fist closes as a whole).
    *[(f"{f}2x", f"{f}3x", 1.0, 0.5, "PIP with MCP of the same finger, weak") for f in "IMRL"],
    # Neighbouring fingers abduct together (spacing kept): a weak coupling.
    ("I2z", "M2z", 1.0, 0.3, "index-middle abduction, weak"),
    ("M2z", "R2z", 1.0, 0.3, "middle-ring abduction, weak"),
    ("R2z", "L2z", 1.0, 0.3, "ring-little abduction, weak"),
    # Cupping of the palm: ring and little CMC flex with their MCPs.
    ("R2x", "R1x", 0.15, 1.0, "ring CMC cups with MCP"),
    ("L2x", "L1x", 0.25, 1.0, "little CMC cups with MCP"),
]

# Stiffness of each DOF [N·m/rad] so that a unit input bends an isolated joint by a plausible
# amount: MCP/PIP flexion about 0.8-1 rad (45-57 deg) per unit, DIP less (it is mostly driven by
# PIP through the coupling), abduction about 0.25 rad, the index/middle CMCs nearly rigid
# (their carpometacarpal joints barely move), ring/little CMCs a little freer.
_DEFAULT_STIFFNESS = {
    "T1x": 1.2, "T1z": 1.5, "T2x": 1.2, "T2z": 5.0, "T3x": 1.0,
    **{f"{f}1x": k for f, k in zip("IMRL", (20.0, 20.0, 6.0, 4.0))},
    **{f"{f}2x": 1.1 for f in "IMRL"},
    **{f"{f}2z": 4.0 for f in "IMRL"},
    **{f"{f}3x": 1.0 for f in "IMRL"},
    **{f"{f}4x": 1.5 for f in "IMRL"},
}


def make_dynamics(stiffness, couplings, dtype=None, *, rest=None) -> Dynamics:
    """A `Dynamics` from a stiffness dict or (25,) array and ``(dof_a, dof_b, slope, gain)``
    couplings (lines through the origin, c = 0); `rest`: the springs' rest posture θ₀ as a
    ``{dof_name: angle_rad}`` dict (others 0) or a (25,) array [rad], default 0."""
    if isinstance(stiffness, dict):
        missing, unknown = [n for n in DOF_NAMES if n not in stiffness], sorted(set(stiffness) - set(DOF_NAMES), key=str)
        if missing or unknown:
            raise ValueError(f"make_dynamics: the stiffness dict needs exactly the 25 DOF names; missing {missing}, unknown {unknown}")
        stiffness = np.array([stiffness[n] for n in DOF_NAMES], float)
    if isinstance(rest, dict):
        rest_arr = np.zeros(N_DOF)
        for name, value in rest.items():
            rest_arr[dof_index(name)] = value
        rest = rest_arr
    rows = np.stack([coupling_row(a, b, s) for a, b, s, *_ in couplings]) if couplings else np.zeros((0, N_DOF))
    gains = np.array([c[3] for c in couplings], float)
    dtype = dtype or jnp.result_type(float)
    return Dynamics(
        jnp.asarray(stiffness, dtype),
        jnp.asarray(rows, dtype),
        jnp.asarray(gains, dtype),
        jnp.zeros(len(couplings), dtype),
        pair_names=tuple((c[0], c[1]) for c in couplings),
        rest=None if rest is None else jnp.asarray(rest, dtype),
    )


def default_dynamics(dtype=None) -> Dynamics:
    """Springs and couplings from the literature (see the comments in `jaxhand.dynamics`)."""
    return make_dynamics(_DEFAULT_STIFFNESS, _DEFAULT_COUPLINGS, dtype)
