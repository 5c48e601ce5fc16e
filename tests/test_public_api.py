"""The public API inspects itself (dm_pix's habit): every export is documented and importable,
the dependency direction holds, and nothing generic is installed at the top of site-packages."""

import inspect
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import jaxhand
from jaxhand import fitting, render

ROOT = Path(__file__).resolve().parents[1]


def _exports(module):
    return [(name, getattr(module, name)) for name in dir(module) if not name.startswith("_")]


@pytest.mark.parametrize("module", [jaxhand, fitting, render], ids=lambda m: m.__name__)
def test_every_export_is_documented(module):
    undocumented = []
    for name, obj in _exports(module):
        if inspect.ismodule(obj) or not (inspect.isfunction(obj) or inspect.isclass(obj)):
            continue
        if not (inspect.getdoc(obj) or "").strip():
            undocumented.append(name)
    assert not undocumented, f"{module.__name__} exports without a docstring: {undocumented}"


def _run_elsewhere(code: str, tmp_path) -> str:
    """Run `code` in a fresh interpreter from a folder outside the repository (so that the
    checkout's own top-level folders are not on sys.path: only what is installed counts)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path, env=env)
    return out.stdout.strip()


def test_core_and_fitting_never_load_gl_numba_matplotlib_or_imageio(tmp_path):
    code = (
        "import sys, json, jaxhand, jaxhand.fitting; jaxhand.default_skeleton(); "
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules} & "
        "{'moderngl', 'glcontext', 'numba', 'matplotlib', 'imageio', 'OpenGL', 'pyrender'}) + "
        "sorted(m for m in sys.modules if m.startswith('jaxhand.render'))))"
    )
    assert json.loads(_run_elsewhere(code, tmp_path)) == []


def test_only_jaxhand_is_installed_at_the_top_level(tmp_path):
    code = (
        "import importlib.util, json, jaxhand.fitting, jaxhand.render; "
        "print(json.dumps({n: importlib.util.find_spec(n) is not None for n in ('fitting', 'render')}))"
    )
    assert json.loads(_run_elsewhere(code, tmp_path)) == {"fitting": False, "render": False}


def test_the_package_data_lies_in_declared_packages_and_the_licenses_ship():
    """setuptools ships the files of declared packages: a parent's pattern that reaches into a
    folder not listed as a package is deprecated and will stop shipping (the hand's mesh, the
    keypoint conventions, the editor's page). So every package-data pattern names files in its
    own package's folder and matches some, and the license is an SPDX expression whose files,
    the vendored data's included, exist (they go into the wheel's metadata)."""
    import tomllib

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    tool = cfg["tool"]["setuptools"]

    def folder(package: str) -> Path:
        prefix = max((p for p in tool["package-dir"] if package == p or package.startswith(p + ".")), key=len)
        return ROOT / tool["package-dir"][prefix] / Path(*package[len(prefix):].split(".")[1:])

    assert [p for p in tool["packages"] if not folder(p).is_dir()] == []
    for package, patterns in tool["package-data"].items():
        assert package in tool["packages"], package
        for pattern in patterns:
            assert "/" not in pattern, f"{package}: {pattern!r} reaches into a subfolder; declare that folder as a package"
            assert any(folder(package).glob(pattern)), f"{package}: {pattern!r} matches no file"
    assert isinstance(cfg["project"]["license"], str), "license: an SPDX expression (a table is deprecated)"
    assert [f for f in cfg["project"]["license-files"] if not (ROOT / f).is_file()] == []
    assert "jaxhand/data/LICENSE.md" in cfg["project"]["license-files"]


def test_no_module_imports_another_modules_private_name():
    """Shared helpers have a public home: no ``from x import _private`` across modules."""
    import ast

    offenders = []
    for folder in ("jaxhand", "fitting", "render"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            tree = ast.parse(path.read_text())
            for node in ast.walk(tree):
                if isinstance(node, ast.ImportFrom) and node.module is not None:
                    for alias in node.names:
                        if alias.name.startswith("_") and not alias.name.startswith("__"):
                            offenders.append(f"{path.relative_to(ROOT)}: from {node.module} import {alias.name}")
    assert not offenders, "\n".join(offenders)


# Exported types that no test names, because the tests receive them from the public function
# named beside each (and check their fields there); the guard below keeps this list honest.
_RECEIVED_FROM = {
    "Kinematics": "forward_kinematics",
    "RenderResult": "Renderer",
    "Calibration": "calibrate_dynamics",
    "ConventionCalibration": "calibrate_convention",
    "CouplingEstimate": "estimate_coupling",
    "CouplingReport": "fit_prior",
    "FitResult": "fit_dynamics",
    "FlexionSession": "flexion_cycles",
    "PriorFit": "fit_prior",
    "SpreadCalibration": "calibrate_spread",
    "SilhouetteDynamicsFit": "fit_dynamics_silhouettes",
    "TrackDynamics": "fit_track_dynamics",
    "LandmarkDetector": "detect_landmarks",  # the detector detect_landmarks opens (MediaPipe)
}


def _default_run_sources() -> str:
    """The source of every test module, less the tests marked slow (the default run's tests; a
    case slow by its parameters still counts: its fast cases run) and this module's table above."""
    import ast

    texts = []
    for path in sorted((ROOT / "tests").glob("*.py")):
        text = path.read_text()
        slow = []
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.AnnAssign | ast.Assign) and "_RECEIVED_FROM" in ast.unparse(node).split("=")[0]:
                slow.append((node.lineno, node.end_lineno))
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                if any(ast.unparse(d).startswith("pytest.mark.slow") for d in node.decorator_list):
                    slow.append((node.decorator_list[0].lineno, node.end_lineno))
        lines = text.splitlines(keepends=True)
        texts.append("".join(line for i, line in enumerate(lines, 1) if not any(a <= i <= b for a, b in slow)))
    return "\n".join(texts)


def test_every_export_is_used_by_the_default_test_run():
    """No loss of coverage of the public API: every function, class and constant that
    `jaxhand`, `jaxhand.fitting` and `jaxhand.render` export is named by a test module outside
    the slow tests (a source scan), or is a result type received from a named, used producer."""
    import re

    source = _default_run_sources()

    def used(name):
        return re.search(rf"\b{re.escape(name)}\b", source) is not None

    unused, exempt_used = [], []
    for module in (jaxhand, fitting, render):
        names = getattr(module, "__all__", None) or [n for n, _ in _exports(module)]
        for name in names:
            if inspect.ismodule(getattr(module, name)):
                continue  # a submodule: its own exports are what the tests call
            if name in _RECEIVED_FROM:
                if used(name):
                    exempt_used.append(name)
                elif not used(_RECEIVED_FROM[name]):
                    unused.append(f"{module.__name__}.{name} (nor its producer {_RECEIVED_FROM[name]})")
            elif not used(name):
                unused.append(f"{module.__name__}.{name}")
    assert not unused, f"exports no default-run test uses: {unused}"
    assert not exempt_used, f"named by a test now: drop from _RECEIVED_FROM: {exempt_used}"


def test_every_keypoint_convention_named_loads():
    for name in fitting.convention_names():
        conv = fitting.keypoint_convention(name)
        assert isinstance(conv, fitting.KeypointConvention) and conv.name == name
