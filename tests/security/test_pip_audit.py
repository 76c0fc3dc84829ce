"""pip-audit of the pinned dependencies (``[project.dependencies]`` and the ``test`` extra of
pyproject.toml) against the PyPI vulnerability service: a known vulnerability fails the test.

Skipped when the audit service cannot be reached, or when it knows none of the pinned
versions (nothing was audited: that is not a pass). Pins it cannot find are reported as a
warning, not a failure.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def _pip_audit() -> str:
    exe = Path(sys.executable).with_name("pip-audit")
    found = str(exe) if exe.exists() else shutil.which("pip-audit")
    if found is None:
        pytest.skip("pip-audit is not installed (pip install -e '.[test]')")
    return found


def pinned_requirements() -> list[str]:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    return [*project["dependencies"], *project["optional-dependencies"]["test"]]


def test_every_dependency_is_pinned() -> None:
    loose = [r for r in pinned_requirements() if "==" not in r]
    assert not loose, f"unpinned dependencies (pip-audit --no-deps needs ==): {loose}"


def test_pinned_dependencies_have_no_known_vulnerabilities(tmp_path: Path) -> None:
    requirements = tmp_path / "requirements.txt"
    requirements.write_text("\n".join(pinned_requirements()) + "\n")
    report = tmp_path / "audit.json"
    cmd = [
        _pip_audit(),
        "--vulnerability-service",
        "pypi",
        "-r",
        str(requirements),
        "--no-deps",
        "--progress-spinner",
        "off",
        "--format",
        "json",
        "-o",
        str(report),
        "--timeout",
        "15",
    ]
    try:
        proc = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            timeout=150,
            env={**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1"},
        )
    except subprocess.TimeoutExpired:
        pytest.skip("pip-audit did not finish in 150 s (audit service unreachable?)")
    if not report.exists() or not report.read_text().strip():
        pytest.skip(f"audit service unreachable: {proc.stderr.strip()[-500:]}")
    deps = json.loads(report.read_text())["dependencies"]
    vulnerable = {
        f"{d['name']}=={d['version']}": [v["id"] for v in d["vulns"]]
        for d in deps
        if d.get("vulns")
    }
    assert not vulnerable, f"known vulnerabilities in pinned dependencies: {vulnerable}"
    skipped = [d["name"] for d in deps if d.get("skip_reason")]
    if skipped and len(skipped) == len(deps):
        pytest.skip(f"the audit service knows none of the {len(deps)} pinned versions")
    if skipped:
        warnings.warn(f"pip-audit could not audit (not found on PyPI): {skipped}", stacklevel=1)
