"""Joint ranges of motion, beyond the paper.

Defaults are rounded from clinical range-of-motion tables (the American Academy of Orthopaedic
Surgeons' "Joint motion: method of measuring and recording", 1965, and the AMA Guides): MCP
flexion 0..90 deg with hyperextension to −30, PIP 0..100, DIP 0..80, MCP abduction ±20, thumb
MCP 0..60, thumb IP −20..80 (hyperextension), thumb CMC flexion −20..50 and abduction −30..45.
The CMCs of the index and middle fingers barely move (a few degrees); those of the ring and
little fingers flex up to about 20 and 30 deg when the palm cups.
"""

from __future__ import annotations

import numbers

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from ._checks import check_trailing_shape, error_if
from .compilation_cache import on_device
from .skeleton import DOF_NAMES, N_DOF

_DEFAULT_DEG: dict[str, tuple[float, float]] = {
    "T1x": (-20.0, 50.0),
    "T1z": (-30.0, 45.0),
    "T2x": (-10.0, 60.0),
    "T2z": (-10.0, 10.0),
    "T3x": (-20.0, 80.0),
    "I1x": (-5.0, 10.0),
    "M1x": (-5.0, 10.0),
    "R1x": (-5.0, 20.0),
    "L1x": (-5.0, 30.0),
    **{f"{f}2x": (-30.0, 90.0) for f in "IMRL"},
    **{f"{f}2z": (-20.0, 20.0) for f in "IMRL"},
    **{f"{f}3x": (0.0, 100.0) for f in "IMRL"},
    **{f"{f}4x": (0.0, 80.0) for f in "IMRL"},
}


def _bad_bounds(lower, upper, xp):
    """Where a (lower, upper) pair does not describe a non-empty interval of real angles:
    NaN, lower > upper, or a bound that is infinite on the wrong side (lower = +inf or
    upper = -inf, e.g. lower = upper = inf, which would clip every angle to infinity)."""
    return ~(lower <= upper) | (lower == xp.inf) | (upper == -xp.inf)


class JointLimits(eqx.Module):
    """Box limits on the 25 joint angles.

    **Fields:**

    - `lower`, `upper`: (25,) bounds [rad]; ``-inf`` / ``inf`` leave a side open.

    Each DOF's bounds must satisfy ``lower <= upper``, with ``lower < +inf`` and
    ``upper > -inf`` (an infinite bound can only leave its own side open) and no NaN;
    ``lower == upper`` (finite) fixes the DOF. Checked at construction when the arrays are
    concrete and, inside jit, by `checked` (which `natural_posture` and `complete_posture` call).
    """

    lower: Float[Array, "25"]
    upper: Float[Array, "25"]

    def __check_init__(self):
        for name in ("lower", "upper"):
            if jnp.shape(getattr(self, name)) != (N_DOF,):
                raise ValueError(f"JointLimits.{name}: expected shape ({N_DOF},), got {jnp.shape(getattr(self, name))}")
        try:
            lo, hi = np.asarray(self.lower), np.asarray(self.upper)
        except Exception:  # traced: checked by `checked()` inside jit instead
            return
        bad = np.flatnonzero(_bad_bounds(lo, hi, np))
        if bad.size:
            names = ", ".join(f"{DOF_NAMES[i]} ({lo[i]:g}, {hi[i]:g})" for i in bad)
            raise ValueError(
                f"JointLimits: lower > upper (or NaN, or a bound infinite on the wrong side) at {names}; "
                "each DOF needs lower <= upper, lower < +inf and upper > -inf"
            )

    def checked(self) -> JointLimits:
        """Self, raising under jit too if a bound pair is invalid (see the class docstring)."""
        bad = _bad_bounds(self.lower, self.upper, jnp)
        return JointLimits(
            error_if(self.lower, jnp.any(bad), "limits: lower > upper (or NaN, or a bound infinite on the wrong side)"),
            self.upper,
        )

    def clip(self, theta: Float[ArrayLike, "*batch 25"]) -> Float[Array, "*batch 25"]:
        """`theta` (*batch, 25) [rad] clipped into the limits."""
        check_trailing_shape("theta", theta, (N_DOF,))
        return jnp.clip(theta, self.lower, self.upper)

    def contains(self, theta: Float[ArrayLike, "*batch 25"], tol: float = 0.0) -> Array:
        """(*batch,) whether every angle of `theta` (*batch, 25) [rad] lies within the limits
        (widened by `tol`, a number >= 0 [rad])."""
        check_trailing_shape("theta", theta, (N_DOF,))
        if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not (tol >= 0 and np.isfinite(tol)):
            raise ValueError(f"tol: expected a finite angle >= 0 [rad], got {tol!r}")
        return jnp.all((theta >= self.lower - tol) & (theta <= self.upper + tol), axis=-1)

    @classmethod
    def from_degrees(cls, ranges: dict[str, tuple[float, float]], dtype=None) -> JointLimits:
        """Limits from ``{dof_name: (lower_deg, upper_deg)}``; DOF not named are unbounded.

        **Raises:** `ValueError` for an unknown DOF name, a value that is not a pair of numbers,
        or bounds that are invalid (see the class docstring).
        """
        if not isinstance(ranges, dict):
            raise ValueError(f"JointLimits.from_degrees: expected a dict {{dof_name: (lower_deg, upper_deg)}}, got {type(ranges).__name__}")
        unknown = set(ranges) - set(DOF_NAMES)
        if unknown:
            raise ValueError(f"JointLimits.from_degrees: unknown DOF names {sorted(unknown, key=str)}")
        for name, pair in ranges.items():
            try:
                ok = len(pair) == 2 and all(np.isscalar(b) and np.isreal(b) and not isinstance(b, (bool, str)) for b in pair)
            except TypeError:
                ok = False
            if not ok:
                raise ValueError(f"JointLimits.from_degrees: {name} must be a pair (lower_deg, upper_deg) of numbers, got {pair!r}")
        lo = np.array([np.deg2rad(ranges[n][0]) if n in ranges else -np.inf for n in DOF_NAMES])
        hi = np.array([np.deg2rad(ranges[n][1]) if n in ranges else np.inf for n in DOF_NAMES])
        dtype = dtype or jnp.result_type(float)
        return cls(on_device(lo, dtype), on_device(hi, dtype))  # no eager op compiles


def default_limits(dtype=None) -> JointLimits:
    """Clinical ranges of motion of an adult hand (see the module docstring)."""
    return JointLimits.from_degrees(_DEFAULT_DEG, dtype)
