"""The least-squares solver the fits of `jaxhand.fitting` use by default.

Levenberg–Marquardt (optimistix) whose damped steps solve the p×p normal equations by
Cholesky (``lineax.Normal(lineax.Cholesky())``) rather than a QR of the full Jacobian, which
XLA's CPU QR makes about 20x slower for these tall Jacobians. (optimistix 0.1.0's
Levenberg–Marquardt with a residual that calls ``lineax.linear_solve`` fails on its first step
with the default forward-mode Jacobian; the residuals here call Cholesky solves with their own
derivative rules instead, which `tests/test_fit.py` keeps as a regression test.)
"""

from __future__ import annotations

import jax
import lineax as lx
import optimistix as optx


def print_progress(**kwargs) -> None:
    """A compact ``verbose`` callback for optimistix solvers: one line per step with the loss
    and step size (the parameter vector ``y`` is left out)."""
    pieces = [(name, value) for key, (name, value) in kwargs.items() if not key.startswith("y")]
    if pieces:
        jax.debug.print(", ".join(f"{name}: {{}}" for name, _ in pieces), *(v for _, v in pieces))


def default_solver(rtol: float = 1e-10, atol: float = 1e-10, verbose: bool = False) -> optx.LevenbergMarquardt:
    """``optimistix.LevenbergMarquardt(rtol, atol, linear_solver=lineax.Normal(lineax.Cholesky()))``.

    **Arguments:**

    - `rtol`, `atol`: optimistix's relative and absolute tolerances (on the parameters and on
      the loss).
    - `verbose`: print each step's progress (`print_progress`).

    **Returns:** the solver (an `optimistix.AbstractLeastSquaresSolver`).
    """
    return optx.LevenbergMarquardt(
        rtol=rtol, atol=atol, linear_solver=lx.Normal(lx.Cholesky()), verbose=print_progress if verbose else False
    )
