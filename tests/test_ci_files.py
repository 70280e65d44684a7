"""The files that build and check the project elsewhere: ``.ci/run`` (what CI runs), the GitHub
Actions workflow that calls it and the Read the Docs configuration, which must agree with it and
with the README's test command."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[1]
CI = ROOT / ".ci" / "run"
WORKFLOW = ROOT / ".github" / "workflows" / "ci.yml"
RTD = ROOT / ".readthedocs.yaml"


def readme_test_command() -> str:
    """The README's test command: the line of its bash blocks that runs pytest."""
    lines = [line for line in (ROOT / "README.md").read_text().splitlines() if "-m pytest" in line]
    assert len(lines) == 1, lines
    return lines[0]


def ci_lines() -> list[str]:
    """The commands of .ci/run, comments and blank lines left out."""
    lines = [line.split(" #", 1)[0].strip() for line in CI.read_text().splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def test_ci_runs_the_readmes_test_command_verbatim() -> None:
    command = readme_test_command()
    assert command.startswith("pip install torch==") and command.endswith("-n 2"), command
    assert command in CI.read_text().splitlines()


def test_ci_installs_from_nothing_into_a_venv_of_its_own() -> None:
    lines = ci_lines()
    command = readme_test_command()
    position = {line: i for i, line in enumerate(lines)}
    # A new .venv (the old one removed), activated before the README's command is defined and
    # called: every install and check after it runs from that environment.
    for step in ("rm -rf .venv", "python3 -m venv .venv", "source .venv/bin/activate"):
        assert step in position, f".ci/run lacks {step!r}"
    assert position["rm -rf .venv"] < position["python3 -m venv .venv"]
    assert position["python3 -m venv .venv"] < position["source .venv/bin/activate"]
    assert position["source .venv/bin/activate"] < position[command]
    # The command sits in a function that is then called: under set -e, a failure inside an &&
    # chain that is a function's last command fails the function, and so stops the script.
    assert "set -euo pipefail" in lines
    assert lines[position[command] - 1] == "tests() {" and lines[position[command] + 1] == "}"
    assert "tests" in lines[position[command] + 2 :]
    # Then the docs and the package, from the same environment.
    rest = lines[position[command] + 2 :]
    assert rest[1] == 'pip install -e ".[docs,release]"', rest
    assert any(line.startswith("python -m sphinx -W") for line in rest)
    assert "cffconvert --validate" in rest
    assert any("python -m build" in line and "twine check --strict" in line for line in rest)
    assert not any(re.search(r"\bpip install\b", line) for line in lines[: position[command]])


def test_ci_script_is_valid_bash_and_executable() -> None:
    subprocess.run(["bash", "-n", str(CI)], check=True)
    assert os.access(CI, os.X_OK)


def workflow() -> dict[Any, Any]:
    return yaml.safe_load(WORKFLOW.read_text())


def test_the_workflow_runs_ci_script_on_ubuntu_with_python_311() -> None:
    data = workflow()
    # YAML 1.1 reads the key `on` as True.
    triggers = data.get("on", data.get(True))
    assert {"push", "pull_request"} <= set(triggers)
    (job,) = data["jobs"].values()
    assert job["runs-on"] == "ubuntu-latest"
    steps = job["steps"]
    uses = [step.get("uses", "").split("@")[0] for step in steps]
    assert uses[:2] == ["actions/checkout", "actions/setup-python"], uses
    assert str(steps[1]["with"]["python-version"]) == "3.11"
    runs = [step["run"] for step in steps if "run" in step]
    assert runs == ["bash .ci/run"], runs


def rtd() -> dict[str, Any]:
    return yaml.safe_load(RTD.read_text())


def test_read_the_docs_builds_the_docs_extra_with_warnings_as_errors() -> None:
    data = rtd()
    assert data["version"] == 2
    assert data["build"]["os"] == "ubuntu-24.04"
    assert str(data["build"]["tools"]["python"]) == "3.11"
    (install,) = data["python"]["install"]
    assert install["method"] == "pip" and install["path"] == "."
    assert install["extra_requirements"] == ["docs"]
    assert data["sphinx"]["configuration"] == "docs/conf.py"
    assert data["sphinx"]["fail_on_warning"] is True
    assert (ROOT / data["sphinx"]["configuration"]).is_file()


def test_read_the_docs_and_ci_agree() -> None:
    data = rtd()
    ci = CI.read_text()
    # The same torch pin, installed before the package.
    pins = set(re.findall(r"torch==[\d.]+", ci))
    assert len(pins) == 1, pins
    (pin,) = pins
    torch_steps = [c for c in data["build"]["jobs"]["pre_install"] if "torch" in c]
    assert torch_steps and all(c.startswith(f"pip install {pin} ") for c in torch_steps)
    # The same Python as the workflow, and the docs built from the folder of docs/conf.py with
    # warnings as errors (fail_on_warning is Sphinx's -W).
    python = workflow()["jobs"]["ci"]["steps"][1]["with"]["python-version"]
    assert str(data["build"]["tools"]["python"]) == str(python)
    (sphinx,) = [line for line in ci_lines() if line.startswith("python -m sphinx")]
    arguments = sphinx.split()
    assert "-W" in arguments
    source = Path(data["sphinx"]["configuration"]).parent
    assert arguments[-2] == str(source), arguments


def test_docs_build_files_are_not_collected_as_tests(tmp_path: Path) -> None:
    """pytest collects docs/ for the guides' code blocks; the Sphinx files there (conf.py, the
    extension, which imports Sphinx) are not guides, and collecting them must not need Sphinx."""
    blocker = tmp_path / "sphinx"
    blocker.mkdir()
    (blocker / "__init__.py").write_text("raise ImportError('sphinx is not installed')\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", "docs"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    assert "docs/getting_started.md::" in out.stdout
    assert "_ext" not in out.stdout and "conf.py" not in out.stdout
