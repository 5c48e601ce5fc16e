"""The README is the front door: its test command is what CI runs, and its snippets run."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _bash_blocks():
    return re.findall(r"```bash\n(.*?)```", README, flags=re.S)


def test_readme_has_two_quick_start_commands_and_ci_runs_the_test_one():
    commands = [b.strip() for b in _bash_blocks()]
    assert commands[0] == "pip install . && jaxhand demo"
    test_command = commands[1]
    assert "pytest" in test_command
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_command in ci.splitlines(), "the test command in .ci/run must be the README's, verbatim"
    assert "python3 -m venv" in ci


def test_api_tour_snippets_run(tmp_path, monkeypatch):
    pytest.importorskip("moderngl")
    monkeypatch.chdir(tmp_path)
    code = "\n".join(re.findall(r"```python\n(.*?)```", README, flags=re.S))
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)  # noqa: S102 - the README's own snippets
    assert (tmp_path / "posed.obj").is_file()
    assert namespace["res"].rgb.shape == (2, 256, 256, 3)
    assert bool(namespace["fit"].converged)
