"""The public API inspects itself (dm_pix's habit): every export is documented and importable,
and the dependency direction holds (jaxhand never imports fitting or render)."""

import inspect
import subprocess
import sys

import pytest

import fitting
import jaxhand
import render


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


def test_jaxhand_never_imports_fitting_or_render():
    code = "import sys, jaxhand; jaxhand.default_skeleton(); print(sorted(m for m in sys.modules if m.split('.')[0] in ('fitting', 'render', 'moderngl')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
