"""Shared helpers for the benchmark scripts: timing, result files and test postures.

Every benchmark warms up first, blocks on its outputs, reports compile time apart from run
time, and writes ``benchmarks/results/<name>.json`` plus ``<name>.md``.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def sparse_flexion_inputs(seed: int):
    """(25,) direct inputs [N·m] of the fit benchmarks' test postures: one or two flexion inputs
    per finger, each uniform in [0.1, 0.9] (their natural posture is the truth to recover)."""
    import numpy as np

    from jaxhand.skeleton import DOF_NAMES

    rng = np.random.default_rng(seed)
    tau = np.zeros(len(DOF_NAMES))
    for f in "TIMRL":
        names = [n for n in DOF_NAMES if n.startswith(f) and n.endswith("x") and n[1] != "1"] if f != "T" else ["T1x", "T2x", "T3x"]
        for n in rng.choice(names, size=rng.integers(1, 3), replace=False):
            tau[DOF_NAMES.index(n)] = rng.uniform(0.1, 0.9)
    return tau


def block(x: Any) -> Any:
    """Block until every JAX array in ``x`` is computed (no-op for NumPy)."""
    import jax

    return jax.block_until_ready(x)


def best_time(fn: Callable[[], Any], *, repeat: int = 5, number: int = 1, min_time: float = 0.0) -> float:
    """Best wall time of ``fn()`` in seconds over ``repeat`` rounds of ``number`` calls.

    ``fn`` must block on its own result. Raises ``number`` until a round lasts ``min_time``.
    """
    while True:
        best = float("inf")
        for _ in range(repeat):
            start = time.perf_counter()
            for _ in range(number):
                fn()
            best = min(best, (time.perf_counter() - start) / number)
        if best * number >= min_time or number >= 1 << 20:
            return best
        number *= 2


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    """Run ``fn()`` once and return (result, seconds)."""
    start = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - start


def machine() -> dict[str, Any]:
    import jax

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "backend": jax.default_backend(),
    }


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return ""
    keys = list(rows[0])
    for row in rows[1:]:
        keys += [k for k in row if k not in keys]

    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(fmt(r.get(k)) for k in keys) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def write_results(name: str, rows: list[dict[str, Any]], *, title: str, notes: str = "", extra: dict | None = None) -> Path:
    """Write ``results/<name>.json`` and ``results/<name>.md``; return the JSON path."""
    payload = {"name": name, "title": title, "machine": machine(), "rows": rows, "notes": notes}
    if extra:
        payload.update(extra)
    _atomic_write(RESULTS / f"{name}.json", json.dumps(payload, indent=2) + "\n")
    md = f"# {title}\n\n{markdown_table(rows)}"
    if notes:
        md += f"\n{notes}\n"
    md += f"\nMachine: {payload['machine']}. Reproduce: `python benchmarks/{name}.py`.\n"
    _atomic_write(RESULTS / f"{name}.md", md)
    return RESULTS / f"{name}.json"
