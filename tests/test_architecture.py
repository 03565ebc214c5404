"""The one direction of flow (ARCHITECTURE.md): ``capture`` imports neither ``kinematics`` nor
``torch_gpdm``; ``kinematics`` does not import ``capture``; ``torch_gpdm``'s core imports neither.
Each check imports every module of a package in a fresh interpreter and looks at ``sys.modules``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FORBIDDEN = {
    "capture": ("torch_gpdm", "kinematics"),
    "kinematics": ("capture",),
    "torch_gpdm": ("capture", "kinematics"),
}


def _modules(package: str) -> list[str]:
    """Dotted names of every module of ``package``, except the CLI that ties the packages together."""
    names = []
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if "app" in parts or parts[-1] == "__main__":
            continue
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_only_downstream(package):
    modules = _modules(package)
    assert modules, f"no modules found for {package}"
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        f"bad = sorted({{m.split('.')[0] for m in sys.modules}} & set({FORBIDDEN[package]!r}))\n"
        "print(','.join(bad))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"{package} imports {result.stdout.strip()} (ARCHITECTURE.md forbids it)"
