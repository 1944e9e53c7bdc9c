"""The package as installed: its console scripts beside the ``python -m`` entry points, and
its licence."""

from __future__ import annotations

import importlib
import importlib.metadata
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = {"twoport-slave": "python -m slave", "twoport-master": "python -m master",
           "twoport-demo": "python -m sim demo",
           "twoport-experiments": "python -m sim experiments"}


def declared_scripts() -> dict[str, str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def test_the_console_scripts_are_declared_and_resolve_to_callables():
    scripts = declared_scripts()
    assert set(SCRIPTS) <= set(scripts)
    for name in SCRIPTS:
        module, _, attribute = scripts[name].partition(":")
        target = getattr(importlib.import_module(module), attribute)
        assert callable(target), name


def test_the_installed_distribution_carries_them():
    installed = {ep.name: ep.value
                 for ep in importlib.metadata.entry_points(group="console_scripts")
                 if ep.name.startswith("twoport-")}
    assert installed == {name: declared_scripts()[name] for name in SCRIPTS}


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_each_script_runs_the_same_command_as_its_python_m_entry_point(name):
    module, _, attribute = declared_scripts()[name].partition(":")
    code = (f"import sys; sys.argv = [{name!r}, '--help']; "
            f"from {module} import {attribute}; raise SystemExit({attribute}())")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"usage: {SCRIPTS[name]} ")


def test_the_licence_is_the_bsd_3_clause_pyproject_names():
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("BSD 3-Clause License")
    assert "Copyright (c) 2026, twoport contributors" in text
    assert "Neither the name of the copyright holder" in text
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == {"text": "BSD-3-Clause"}
