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

**Two energies ship.** `default_dynamics()` is calibrated to published measurements of real
hands (`PUBLISHED_FIGURES`: spreads, correlations and mean angles of postures in daily use),
read as the Gaussian posture prior ``exp(−E/T)`` of `jaxhand.prior` at the temperature
`PRIOR_TEMPERATURE`; `handset_dynamics()` is the earlier energy whose gains were set by hand.
Figures of the calibrated model against the published ones: benchmarks/results/prior.md.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import array_module, check_finite, check_nonnegative, check_positive, check_trailing_shape
from .compilation_cache import on_device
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
        if rest is None and array_module(stiffness) is jnp:
            rest = jnp.zeros_like(stiffness)
        elif rest is None:  # zeros on the host (no eager op compiles)
            rest = on_device(np.zeros(np.shape(stiffness)), jnp.result_type(stiffness))
        self.rest = rest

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
        """Self, with value checks that raise under jit too: stiffness > 0, gains >= 0, finite.
        Shapes are checked again (`jax.tree.map` builds a Dynamics without its checks)."""
        if jnp.ndim(self.stiffness) > 1:
            raise ValueError(
                f"Dynamics.stiffness: expected shape ({N_DOF},), got {jnp.shape(self.stiffness)}: several hands' Dynamics "
                "stacked (as fit_dynamics_batch returns); jax.vmap over them"
            )
        self.__check_init__()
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

    def rhs(self, tau_hat: Float[ArrayLike, "*batch 25"]) -> Float[Array, "*batch 25"]:
        """``τ̂ + AᵀWc + Kθ₀``: the right-hand side of eq. (7) (``τ̂`` alone in the paper)."""
        return jnp.asarray(tau_hat) + (self.coupling.T @ (self.gains * self.offset) + self.stiffness * self.rest)


def inner_energy(dyn: Dynamics, theta: Float[ArrayLike, "*batch 25"]) -> Float[Array, "*batch"]:
    """``J = ½ ΘᵀWΘ`` with ``Θ = Aθ − c`` (eq. 2)."""
    check_trailing_shape("theta", theta, (N_DOF,))
    big_theta = theta @ dyn.coupling.T - dyn.offset
    return 0.5 * jnp.sum(dyn.gains * big_theta**2, axis=-1)


def inner_force(dyn: Dynamics, theta: Float[ArrayLike, "*batch 25"]) -> Float[Array, "*batch 25"]:
    """``τ_c = −∂J/∂θ = −AᵀW(Aθ − c)``, which is ``−AᵀWAθ`` for c = 0 (eqs. 3–4)."""
    check_trailing_shape("theta", theta, (N_DOF,))
    return -((jnp.asarray(theta) @ dyn.coupling.T - dyn.offset) * dyn.gains) @ dyn.coupling


def spring_energy(dyn: Dynamics, theta: Float[ArrayLike, "*batch 25"]) -> Float[Array, "*batch"]:
    """``½ (θ − θ₀)ᵀK(θ − θ₀)``, the energy stored in the virtual springs."""
    return 0.5 * jnp.sum(dyn.stiffness * (theta - dyn.rest) ** 2, axis=-1)


def total_energy(dyn: Dynamics, theta: Float[ArrayLike, "*batch 25"], tau_hat: Float[ArrayLike, "*batch 25"] | None = None) -> Float[Array, "*batch"]:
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


# The hand-set couplings: (dof_a, dof_b, slope of θ_b against θ_a, gain W [N·m/rad]), each with its
# source or reasoning. The gains are relative to the stiffnesses below.
_HANDSET_COUPLINGS: list[tuple[str, str, float, float, str]] = [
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
_HANDSET_STIFFNESS = {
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
    for k, c in enumerate(couplings):
        if isinstance(c, str) or len(c) < 4:
            raise ValueError(f"make_dynamics: coupling {k}: expected (dof_a, dof_b, slope, gain), got {c!r}")
        if dof_index(c[0]) == dof_index(c[1]):
            raise ValueError(f"make_dynamics: coupling {k} pairs {c[0]} with itself; a coupling needs two different DOF")
    rows = np.stack([coupling_row(a, b, s) for a, b, s, *_ in couplings]) if couplings else np.zeros((0, N_DOF))
    gains = np.array([c[3] for c in couplings], float)
    dtype = dtype or jnp.result_type(float)
    return Dynamics(
        on_device(stiffness, dtype),
        on_device(rows, dtype),
        on_device(gains, dtype),
        on_device(np.zeros(len(couplings)), dtype),
        pair_names=tuple((c[0], c[1]) for c in couplings),
        rest=None if rest is None else on_device(rest, dtype),
    )


def handset_dynamics(dtype=None) -> Dynamics:
    """The hand-set energy: gains chosen as "plausible" from the literature's qualitative
    findings (see the comments in `jaxhand.dynamics`), rest posture 0 as in the paper. Kept for
    comparison with the calibrated `default_dynamics()`."""
    return make_dynamics(_HANDSET_STIFFNESS, _HANDSET_COUPLINGS, dtype)


# --------------------------------------------------------------------------------------------
# The calibrated default: published figures of real hands, and the energy fitted to them.

PRIOR_TEMPERATURE = 0.1
"""The temperature T [N·m] at which `default_dynamics()` is read as the posture prior
``exp(−E/T)`` (`jaxhand.prior`). It fixes the calibration's scale gauge: with T = 0.1 the
calibrated stiffnesses keep the hand-set energy's scale (a unit input bends an isolated finger
joint by about one radian), so `natural_posture` under the same inputs moves comparably."""


class PublishedFigure(NamedTuple):
    """One published figure of real hands that the calibrated energy is fitted to or checked
    against (`PUBLISHED_FIGURES`; the model's value: `jaxhand.prior.implied_figure`).

    **Fields:**

    - `kind`: ``"mean"`` (deg), ``"sd"`` (deg), ``"correlation"``, ``"residual_sd"`` (deg: the
      standard deviation of `dofs[1]` left by a linear fit on `dofs[0]`), ``"ratio"`` (mean of
      `dofs[1]` over mean of `dofs[0]`), ``"pc2_share"`` (share of the variance of the angles
      `dofs`, in degrees, carried by the first two principal components; `value` a lower bound)
      or ``"individuation"`` (Häger-Ross & Schieber's index for the finger `dofs[0]`, proxy in
      `jaxhand.prior.implied_figure`).
    - `dofs`: DOF names (or a finger letter for ``"individuation"``).
    - `value`: the figure.
    - `tolerance`: its uncertainty, the scale of its residual in the calibration.
    - `fitted`: whether the calibration fits it (False: reported only).
    - `source`: authors, year, title, table or figure.
    - `derivation`: how `value` follows from the published numbers ("" when quoted as is).
    """

    kind: str
    dofs: tuple[str, ...]
    value: float
    tolerance: float
    fitted: bool
    source: str
    derivation: str = ""


_BAIN = ("Bain GI, Polites N, Higgs BG, Heptinstall RJ, McGrath AM (2015), 'The functional range of "
         "motion of the finger joints', J Hand Surg Eur 40(4):406-411, abstract")
_HAYASHI = ("Hayashi H, Shimizu H (2013), 'Essential motion of metacarpophalangeal joints during "
            "activities of daily living', J Hand Ther 26(1):69-73, abstract")
_HUME = ("Hume MC, Gellman H, McKellop H, Brumfield RH (1990), 'Functional range of motion of the "
         "joints of the hand', J Hand Surg Am 15(2):240-243, abstract")
_GONZALEZ = ("Gonzalez V, Rowson J, Yoxall A (2016), 'Analysing finger interdependencies during the "
             "Purdue Pegboard Test and comparative activities of daily living', J Hand Ther 30:80-88, abstract")
_RODA = ("Roda-Sales A, Sancho-Bru JL, Vergara M (2022), 'Studying kinematic linkage of finger joints: "
         "estimation of kinematics of distal interphalangeal joints during manipulation', PeerJ 10:e14051, abstract")
_SANTELLO = ("Santello M, Flanders M, Soechting JF (1998), 'Postural hand synergies for tool use', "
             "J Neurosci 18(23):10105-10115, abstract")
_HAGER_ROSS = ("Hager-Ross C, Schieber MH (2000), 'Quantifying the independence of human finger "
               "movements: comparisons of digits, hands, and movement frequencies', J Neurosci 20(22):8542-8550")
_PASSIVE_MCP = ("'Stiffness in the metacarpo-phalangeal joints of young adults' (arthrograph study of 55 "
                "subjects aged 18-25), abstract")

# A 90% range [lo, hi] of a normal variable is mean ± 1.645 sd: sd = (hi − lo) / 3.29.
_Z90 = 3.29
# Bain 2015: the functional range (needed for 90% of 20 daily tasks), fingers pooled:
# MCP 19-71 deg, PIP 23-87 deg, DIP 10-64 deg.
_BAIN_RANGE = {"2x": (19.0, 71.0), "3x": (23.0, 87.0), "4x": (10.0, 64.0)}
# Hayashi 2013: MCP range needed for all 19 daily tasks, per finger (-10 to 60/75/80/85 deg): the
# widths (70, 85, 90, 95 deg) split Bain's pooled MCP spread by finger (ulnar digits move more,
# as Bain 2015 also reports).
_HAYASHI_MCP_WIDTH = {"I": 70.0, "M": 85.0, "R": 90.0, "L": 95.0}


def _published_figures() -> list[PublishedFigure]:
    figs = []
    mean_width = sum(_HAYASHI_MCP_WIDTH.values()) / 4.0
    for f in "IMRL":
        for lvl, (lo, hi) in _BAIN_RANGE.items():
            figs.append(PublishedFigure("mean", (f"{f}{lvl}",), (lo + hi) / 2.0, 5.0, False, _BAIN,
                                        f"centre of the functional range {lo:g}-{hi:g} deg"))
            sd = (hi - lo) / _Z90
            how = f"(hi - lo)/3.29 of the 90% functional range {lo:g}-{hi:g} deg"
            if lvl == "2x":
                sd *= _HAYASHI_MCP_WIDTH[f] / mean_width
                how += f", times {f}'s share of the MCP range widths of {_HAYASHI.split(',')[0]} et al. 2013 ({_HAYASHI_MCP_WIDTH[f]:g}/{mean_width:g})"  # noqa: E501
            figs.append(PublishedFigure("sd", (f"{f}{lvl}",), sd, 0.1 * sd, True, _BAIN, how))
    for a, b in (("I", "M"), ("M", "R"), ("R", "L")):
        figs.append(PublishedFigure("correlation", (f"{a}2x", f"{b}2x"), 0.8, 0.1, True, _GONZALEZ,
                                    "midpoint of the 0.7-0.9 cross-correlation of MCP flexion in the formation and manipulation phases of daily tasks"))  # noqa: E501
    for a, b in (("I", "R"), ("I", "L"), ("M", "L")):
        figs.append(PublishedFigure("correlation", (f"{a}2x", f"{b}2x"), 0.8, 0.1, False, _GONZALEZ,
                                    "as above; pairs of non-neighbouring fingers, reported only"))
    # Roda-Sales 2022: DIP from PIP by linear fits, mean absolute error 5.87-13.67 deg per task;
    # for normal residuals sd = MAE·sqrt(pi/2), and we take the range's midpoint (9.77 deg).
    for f in "IMRL":
        figs.append(PublishedFigure("residual_sd", (f"{f}3x", f"{f}4x"), 9.77 * 1.2533, 4.9, True, _RODA,
                                    "sqrt(pi/2) x 9.77 deg, the midpoint of the per-task mean absolute errors 5.87-13.67 deg of DIP predicted linearly from PIP; tolerance half the implied 7.4-17.1 deg"))  # noqa: E501
    for f in "IMRL":
        figs.append(PublishedFigure("ratio", (f"{f}3x", f"{f}4x"), 39.0 / 60.0, 0.05, False, _HUME,
                                    "mean functional DIP/PIP flexion, 39/60 deg"))
        figs.append(PublishedFigure("ratio", (f"{f}2x", f"{f}3x"), 60.0 / 61.0, 0.1, False, _HUME,
                                    "mean functional PIP/MCP flexion, 60/61 deg"))
    figs.append(PublishedFigure("mean", ("T2x",), 21.0, 5.0, False, _HUME, "mean functional thumb MCP flexion"))
    figs.append(PublishedFigure("mean", ("T3x",), 18.0, 5.0, False, _HUME, "mean functional thumb IP flexion"))
    for f in "IMRL":
        figs.append(PublishedFigure("mean", (f"{f}2x",), 33.2, 8.0, False, _PASSIVE_MCP,
                                    "passive equilibrium ('resting angle of flexion') of the MCP, mean of 16-44 deg; compared with the springs' rest posture θ₀, not fitted"))  # noqa: E501
    santello = ("T1x", "T1z", "T2x", "T3x", "I2x", "I3x", "M2x", "M3x", "R2x", "R3x", "L2x", "L3x", "I2z", "R2z", "L2z")
    figs.append(PublishedFigure("pc2_share", santello, 0.80, 0.05, False, _SANTELLO,
                                "'the first two components could account for >80% of the variance' of 15 joint angles in grasps of 57 imagined objects; our 15 DOF stand in for theirs (thumb rotation, MCP and IP, finger MCP and PIP, three abductions); reported only: with the thumb's and the abductions' spreads unmeasured (hand-set), no finger coupling can reach it"))  # noqa: E501
    # Häger-Ross & Schieber 2000, individuation index per finger (right hand): read from
    # secondary tabulations of the paper's results, not from its own table.
    for f, ii in (("I", 0.982), ("M", 0.937), ("R", 0.907), ("L", 0.943)):
        figs.append(PublishedFigure("individuation", (f,), ii, 0.05, False, _HAGER_ROSS,
                                    "individuation index of instructed flexion (as tabulated by secondary sources, not verified at the source); reported only: it measures movements made with the other fingers held still on purpose, which a posture prior of daily use need not reproduce"))  # noqa: E501
    return figs


PUBLISHED_FIGURES: tuple[PublishedFigure, ...] = tuple(_published_figures())
"""The published figures behind `default_dynamics()` (fitted) and beside it (reported), each
with its source and derivation. benchmarks/prior.py tables the model's value of each."""


def calibration_mean() -> np.ndarray:
    """(25,) the calibrated prior's mean posture [rad]: the centres of the functional ranges
    of Bain 2015 for the finger MCP, PIP and DIP, the mean functional thumb MCP and IP flexions
    of Hume 1990 (`PUBLISHED_FIGURES`); the ring and little CMCs on the hand-set cupping lines
    0 (the skeleton's rest) where no figure exists."""
    mean = np.zeros(N_DOF)
    for fig in PUBLISHED_FIGURES:
        if fig.kind == "mean" and fig.source in (_BAIN, _HUME):
            mean[dof_index(fig.dofs[0])] = np.deg2rad(fig.value)
    return mean


_MEAN_DEG = {f"{f}{lvl}": (lo + hi) / 2.0 for f in "IMRL" for lvl, (lo, hi) in _BAIN_RANGE.items()}

# The calibrated energy's couplings: (dof_a, dof_b, slope of θ_b against θ_a, source). Every line
# passes through the mean posture (offsets c = A·mean, `with_mean`) and the springs rest there.
_CALIBRATED_GRAPH: list[tuple[str, str, float, str]] = [
    # DIP with PIP: slope 37/55 from the centres of Bain 2015's functional ranges (the 2/3 of
    # the animation literature, Rijpkema & Girard 1991); gain fitted to Roda-Sales 2022.
    *[(f"{f}3x", f"{f}4x", _MEAN_DEG[f"{f}4x"] / _MEAN_DEG[f"{f}3x"], "DIP with PIP") for f in "IMRL"],
    # PIP with MCP of the same finger: slope 55/45 (Bain 2015 centres); no figure of their
    # coupling was found: the hand-set gain.
    *[(f"{f}2x", f"{f}3x", _MEAN_DEG[f"{f}3x"] / _MEAN_DEG[f"{f}2x"], "PIP with MCP (hand-set gain)") for f in "IMRL"],
    # MCP flexion of neighbouring fingers: gain fitted to Gonzalez 2016's 0.7-0.9 correlation.
    ("I2x", "M2x", 1.0, "index-middle MCP"),
    ("M2x", "R2x", 1.0, "middle-ring MCP"),
    ("R2x", "L2x", 1.0, "ring-little MCP"),
    # PIP flexion of neighbouring fingers (the flexor digitorum muscles are shared): no figure
    # was found; an assumption, not a measurement: tied to the MCP pair's fitted gain (joints of
    # neighbouring fingers correlate the more the closer they are, Gracia-Ibanez et al. 2020,
    # 'Sharing of hand kinematic synergies across subjects in daily living activities', Sci Rep
    # 10:6116, Introduction).
    ("I3x", "M3x", 1.0, "index-middle PIP"),
    ("M3x", "R3x", 1.0, "middle-ring PIP"),
    ("R3x", "L3x", 1.0, "ring-little PIP"),
    # No figure found for these: the hand-set couplings, gains as hand-set (the thumb IP line
    # through Hume 1990's mean thumb MCP and IP flexions, 21 and 18 deg).
    ("T2x", "T3x", 18.0 / 21.0, "thumb IP with MCP (hand-set gain)"),
    ("T1x", "T2x", 1.0, "thumb CMC with MCP (hand-set gain)"),
    ("I2z", "M2z", 1.0, "index-middle abduction (hand-set gain)"),
    ("M2z", "R2z", 1.0, "middle-ring abduction (hand-set gain)"),
    ("R2z", "L2z", 1.0, "ring-little abduction (hand-set gain)"),
    ("R2x", "R1x", 0.15, "ring CMC cups with MCP (hand-set gain)"),
    ("L2x", "L1x", 0.25, "little CMC cups with MCP (hand-set gain)"),
]
_HANDSET_GAIN = {(a, b): g for a, b, _, g, *_ in _HANDSET_COUPLINGS}

CALIBRATED_STIFFNESS_DOF: tuple[str, ...] = tuple(f"{f}{lvl}" for f in "IMRL" for lvl in ("2x", "3x", "4x"))
"""The DOF whose stiffness the calibration fits (the others keep the hand-set values)."""
CALIBRATED_GAIN_PAIRS: tuple[tuple[str, str], ...] = (
    *[(f"{f}3x", f"{f}4x") for f in "IMRL"], ("I2x", "M2x"), ("M2x", "R2x"), ("R2x", "L2x")
)
"""The couplings whose gains the calibration fits (the others keep the hand-set gains)."""
TIED_GAIN_PAIRS: dict[tuple[str, str], tuple[str, str]] = {
    (f"{a}3x", f"{b}3x"): (f"{a}2x", f"{b}2x") for a, b in (("I", "M"), ("M", "R"), ("R", "L"))
}
"""Couplings whose gain the calibration ties to another's (PIP pairs to the MCP pairs)."""


def calibration_template(dtype=None) -> Dynamics:
    """The calibrated energy's graph with its starting values: hand-set stiffnesses, hand-set
    gains where the hand-set energy has the pair (0.5 where it does not), the mean of
    `calibration_mean()`. `jaxhand.fitting.calibrate_dynamics` fits it to `PUBLISHED_FIGURES`."""
    couplings = [(a, b, s, _HANDSET_GAIN.get((a, b), 0.5)) for a, b, s, _ in _CALIBRATED_GRAPH]
    return with_mean(make_dynamics(_HANDSET_STIFFNESS, couplings, dtype), calibration_mean())


def with_mean(dyn: Dynamics, mean) -> Dynamics:
    """`dyn` with every coupling line moved through `mean` (25,) [rad] (offsets ``c = A·mean``)
    and the springs resting there (``θ₀ = mean``): then the natural posture under no input is
    `mean`, whatever K and W, and K, W (the covariance of the posture prior) are unchanged."""
    if not isinstance(dyn, Dynamics):
        raise ValueError(f"dyn: expected a jaxhand Dynamics, got {type(dyn).__name__}")
    if jnp.shape(mean) != (N_DOF,):
        raise ValueError(f"mean: expected shape ({N_DOF},), got {jnp.shape(mean)}")
    dtype = dyn.stiffness.dtype
    if array_module(mean, dyn.coupling) is np:  # on the host: an eager product compiles a program
        m = np.asarray(mean, np.float64)
        offset, mean = on_device(np.asarray(dyn.coupling, np.float64) @ m, dtype), on_device(m, dtype)
    else:
        mean = jnp.asarray(mean, dtype)
        offset = dyn.coupling @ mean
    return eqx.tree_at(lambda d: (d.offset, d.rest), dyn, (offset, mean))


# The calibration's result (`jaxhand.fitting.calibrate_dynamics(calibration_template())`, run by
# `python benchmarks/prior.py --calibrate`; tests/test_prior.py checks that it reproduces these).
_CALIBRATED_K: dict[str, float] = {
    "I2x": 1.228, "I3x": 0.06804, "I4x": 0.3784, "M2x": 0.009824,
    "M3x": 0.01672, "M4x": 0.1675, "R2x": 0.01196, "R3x": 0.01663,
    "R4x": 0.1666, "L2x": 0.1006, "L3x": 0.1245, "L4x": 0.3858,
}
_CALIBRATED_W: dict[tuple[str, str], float] = {
    ("I3x", "I4x"): 2.663, ("M3x", "M4x"): 3.384,
    ("R3x", "R4x"): 3.389, ("L3x", "L4x"): 2.63,
    ("I2x", "M2x"): 6.157, ("M2x", "R2x"): 5.506,
    ("R2x", "L2x"): 5.175,
}


def default_dynamics(dtype=None) -> Dynamics:
    """The hand's energy calibrated to published measurements of real hands.

    Stiffnesses of the finger flexions and gains of the finger couplings fitted so that the
    posture prior ``exp(−E/T)`` at ``T = PRIOR_TEMPERATURE`` has the spreads and correlations of
    `PUBLISHED_FIGURES`; its mean posture (the natural posture under no input) is
    `calibration_mean()`: the springs rest there (θ₀) and every coupling line passes through it
    (offsets c, `with_mean`). Where no figure exists the
    hand-set values stand (see `handset_dynamics`). **Returns:** a `Dynamics`.
    """
    stiffness = {**_HANDSET_STIFFNESS, **_CALIBRATED_K}
    gains = {**_CALIBRATED_W, **{p: _CALIBRATED_W[q] for p, q in TIED_GAIN_PAIRS.items()}}
    couplings = [(a, b, s, gains.get((a, b), _HANDSET_GAIN.get((a, b), 0.5))) for a, b, s, _ in _CALIBRATED_GRAPH]
    return with_mean(make_dynamics(stiffness, couplings, dtype), calibration_mean())
