"""The free parameters of a dynamics fit and the scale gauge: a static map ``y <-> Dynamics``.

**Parametrisation.** ``K = exp(κ)``, ``W = exp(ω)`` (positive). With ``fit_coupling`` each
row of A is the unit normal ``(−sin φ_k, cos φ_k)`` on its pair (`coupling_row`'s convention,
slope ``tan φ_k``), so W alone carries the coupling's scale. With ``fit_offset`` the lines'
intercepts c are free (rad), with ``fit_rest`` the springs' rest posture θ₀ (rad).

**Scale gauge.** Multiplying K, W and τ̂ by one factor leaves every posture unchanged. With known
nonzero inputs τ̂ the inputs fix the scale and there is no gauge (``"none"``). With driven
angles and zero inputs only ratios are identifiable, and only within each set of DOF joined by
couplings (a connected component of the pair graph: H is block diagonal over them, and each
block has its own scale; a DOF without any coupling, like T1z or I1x in the default model, is
a component of its own whose K cannot be learnt without inputs at all).
``"geometric_mean"`` holds the geometric mean of K in every component at its initial value;
``"<DOF name>"`` holds that DOF's stiffness in its component (and the geometric mean in the
others). `resolve_gauge` turns ``"auto"`` into ``"none"`` when the data hold any nonzero
input, else ``"geometric_mean"``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from jaxhand.dynamics import Dynamics, coupling_pairs
from jaxhand.skeleton import DOF_NAMES, N_DOF

LOG_BOUND = 80.0
"""|log K| and |log W| are held within this bound when unpacked (e^±80 is finite and non-zero in
float32 and float64): an undamped step (Gauss-Newton) that throws a log-parameter to -1000 would
otherwise make a spring exactly 0, and the equilibrium solve refuse it, mid-fit."""


def resolve_gauge(gauge: str, has_inputs: bool) -> str:
    """``"auto"`` -> ``"none"`` with nonzero inputs, else ``"geometric_mean"``; other values
    are checked and returned. Raises `ValueError` for an unknown gauge."""
    if gauge == "auto":
        return "none" if has_inputs else "geometric_mean"
    if gauge in ("none", "geometric_mean") or gauge in DOF_NAMES:
        return gauge
    raise ValueError(f"gauge: expected 'auto', 'none', 'geometric_mean' or a DOF name, got {gauge!r}")


@dataclass(frozen=True)
class DynamicsParametrisation:
    """Static map between a fit's free parameter vector ``y`` (p,) and a `Dynamics`.

    ``y`` holds, in order: log K of the DOF not held by the gauge (`k_free`), log W (m), then
    with ``fit_coupling`` the lines' angles φ (m), with ``fit_offset`` the intercepts c (m),
    with ``fit_rest`` the rest posture θ₀ (25). Build one with `create`; it is hashable (a
    static argument under jit).

    **Fields:**

    - `m`: number of couplings; `pair_a`, `pair_b`: the DOF index pair of each row of A.
    - `fit_coupling`, `fit_offset`, `fit_rest`: which optional parts are free.
    - `gauge`: ``"none"``, ``"geometric_mean"`` or a DOF name (module docstring).
    - `names`: the physical parameters reported by `physical_map`, e.g. ``"K[I2x]"``,
      ``"W[I3x-I4x]"``, ``"slope[I3x-I4x]"``, ``"c[I3x-I4x]"``, ``"rest[I3x]"``.
    """

    m: int
    pair_a: tuple[int, ...]
    pair_b: tuple[int, ...]
    fit_coupling: bool
    fit_offset: bool
    fit_rest: bool
    gauge: str
    names: tuple[str, ...]

    @classmethod
    def create(
        cls, initial: Dynamics, *, fit_coupling: bool = False, fit_offset: bool = False, fit_rest: bool = False, gauge: str = "none"
    ) -> DynamicsParametrisation:
        """The parametrisation of `initial`'s couplings (each row of A must couple a pair of DOF
        when `fit_coupling` or `fit_offset`; `gauge` as `resolve_gauge` returns it)."""
        if gauge == "auto":
            raise ValueError("gauge: resolve 'auto' against the data first (resolve_gauge)")
        gauge = resolve_gauge(gauge, True)
        m = initial.n_couplings
        named = bool(fit_coupling or fit_offset or initial.pair_names)
        a, b = coupling_pairs(initial) if named else (np.zeros(m, int), np.zeros(m, int))
        pairs = [f"{DOF_NAMES[i]}-{DOF_NAMES[j]}" for i, j in zip(a, b)] if named else [str(k) for k in range(m)]
        names = [f"K[{n}]" for n in DOF_NAMES] + [f"W[{p}]" for p in pairs]
        names += [f"slope[{p}]" for p in pairs] if fit_coupling else []
        names += [f"c[{p}]" for p in pairs] if fit_offset else []
        names += [f"rest[{n}]" for n in DOF_NAMES] if fit_rest else []
        return cls(m, tuple(int(i) for i in a), tuple(int(j) for j in b), bool(fit_coupling), bool(fit_offset), bool(fit_rest), gauge, tuple(names))

    @property
    def components(self) -> tuple[tuple[int, ...], ...]:
        """DOF sets joined by couplings (connected components of the pair graph)."""
        parent = list(range(N_DOF))

        def root(i):
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        for a, b in zip(self.pair_a, self.pair_b):
            parent[root(a)] = root(b)
        groups: dict[int, list[int]] = {}
        for i in range(N_DOF):
            groups.setdefault(root(i), []).append(i)
        return tuple(tuple(g) for g in sorted(groups.values()))

    @property
    def _named(self) -> int | None:
        return None if self.gauge in ("none", "geometric_mean") else DOF_NAMES.index(self.gauge)

    @property
    def held(self) -> tuple[tuple[int, tuple[int, ...]], ...]:
        """(held DOF, its component) per gauge constraint. In each component one DOF's
        log K is ``Σ_component log K0 − Σ_others``: the component's geometric mean is held
        (or, with a DOF-name gauge, that DOF's own K in its component)."""
        if self.gauge == "none":
            return ()
        return tuple((self._named if self._named in comp else comp[0], comp) for comp in self.components)

    @property
    def k_free(self) -> tuple[int, ...]:
        """The DOF whose log K is a free parameter."""
        held = {h for h, _ in self.held}
        return tuple(i for i in range(N_DOF) if i not in held)

    @property
    def n_params(self) -> int:
        """p, the length of ``y``."""
        return len(self.k_free) + self.m * (1 + int(self.fit_coupling) + int(self.fit_offset)) + N_DOF * int(self.fit_rest)

    def k_map(self, dtype) -> Float[Array, "25 p_k"]:
        """d log K / d y_K (a constant matrix)."""
        free = self.k_free
        col = {i: j for j, i in enumerate(free)}
        g = np.zeros((N_DOF, len(free)))
        g[list(free), np.arange(len(free))] = 1.0
        for h, comp in self.held:
            if h != self._named:  # geometric mean held: the held DOF compensates the others
                for i in comp:
                    if i != h:
                        g[h, col[i]] = -1.0
        return jnp.asarray(g, dtype)

    def k_fixed(self, template: Dynamics) -> Float[Array, "25"]:
        """The constant part of log K: the held sums (or the held DOF's own log K)."""
        log_k0 = jnp.log(template.stiffness)
        out = jnp.zeros(N_DOF, log_k0.dtype)
        for h, comp in self.held:
            value = log_k0[h] if h == self._named else jnp.sum(log_k0[jnp.asarray(comp)])
            out = out.at[h].set(value)
        return out

    def _row_norm2(self, dyn):
        if not self.fit_coupling:
            return jnp.ones_like(dyn.gains)
        return jnp.sum(dyn.coupling**2, axis=1)

    def pack(self, dyn: Dynamics) -> Float[Array, " p"]:
        """``y`` of `dyn` (rows of A are normalised to unit normals when `fit_coupling`)."""
        log_k = jnp.log(dyn.stiffness)
        parts = [log_k[jnp.asarray(self.k_free, int)], jnp.log(dyn.gains * self._row_norm2(dyn))]
        if self.fit_coupling:
            r = jnp.arange(self.m)
            parts.append(jnp.arctan2(-dyn.coupling[r, jnp.asarray(self.pair_a)], dyn.coupling[r, jnp.asarray(self.pair_b)]))
        if self.fit_offset:
            parts.append(dyn.offset / jnp.sqrt(self._row_norm2(dyn)))
        if self.fit_rest:
            parts.append(dyn.rest)
        return jnp.concatenate(parts)

    def unpack(self, y: Float[ArrayLike, " p"], template: Dynamics) -> Dynamics:
        """The `Dynamics` at ``y``; `template` supplies what is not fitted (and the gauge)."""
        nk, m = len(self.k_free), self.m
        log_k = self.k_map(y.dtype) @ y[:nk] + self.k_fixed(template).astype(y.dtype)
        i = nk
        gains = jnp.exp(jnp.clip(y[i : i + m], -LOG_BOUND, LOG_BOUND))
        i += m
        coupling, offset, rest = template.coupling, template.offset, template.rest
        if self.fit_coupling:
            phi = y[i : i + m]
            i += m
            r = jnp.arange(m)
            coupling = (
                jnp.zeros((m, N_DOF), y.dtype)
                .at[r, jnp.asarray(self.pair_a)]
                .set(-jnp.sin(phi))
                .at[r, jnp.asarray(self.pair_b)]
                .set(jnp.cos(phi))
            )
            if not self.fit_offset:
                offset = offset / jnp.sqrt(self._row_norm2(template))
        if self.fit_offset:
            offset = y[i : i + m]
            i += m
        if self.fit_rest:
            rest = y[i : i + N_DOF]
        log_k = jnp.clip(log_k, -LOG_BOUND, LOG_BOUND)
        return Dynamics(jnp.exp(log_k), coupling, gains, offset, pair_names=template.pair_names, rest=rest)

    def physical_map(self, y: Float[ArrayLike, " p"]) -> Float[Array, "q p"]:
        """d(log K, log W, slope, c, θ₀) / dy: to express the covariance in physical parameters."""
        nk, m = len(self.k_free), self.m
        blocks = [jnp.concatenate([self.k_map(y.dtype), jnp.zeros((N_DOF, self.n_params - nk), y.dtype)], 1)]
        eye = jnp.eye(self.n_params, dtype=y.dtype)
        blocks.append(eye[nk : nk + m])
        i = nk + m
        if self.fit_coupling:
            phi = y[i : i + m]
            blocks.append(eye[i : i + m] * (1.0 / jnp.cos(phi) ** 2)[:, None])  # d tanφ / dφ
            i += m
        if self.fit_offset:
            blocks.append(eye[i : i + m])
            i += m
        if self.fit_rest:
            blocks.append(eye[i : i + N_DOF])
        return jnp.concatenate(blocks, 0)
