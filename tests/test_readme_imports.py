"""Every import the README shows resolves: its snippets name the package's real paths."""

from __future__ import annotations

import importlib
import importlib.util
import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
FROM_IMPORT = re.compile(r"^\s*from ((?:capture|kinematics|torch_gpdm)[\w.]*) import ([\w, ]+?)\s*(?:#.*)?$", re.M)


def _imports() -> list[tuple[str, str]]:
    return [(module, name.strip()) for module, names in FROM_IMPORT.findall(README.read_text())
            for name in names.split(",") if name.strip()]


def test_the_readme_shows_imports():
    assert len(_imports()) >= 10


@pytest.mark.parametrize(("module", "name"), _imports())
def test_each_readme_import_resolves(module, name):
    imported = importlib.import_module(module)
    assert hasattr(imported, name) or importlib.util.find_spec(f"{module}.{name}") is not None, (
        f"README: 'from {module} import {name}' does not resolve")
