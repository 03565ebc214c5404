"""The six rules of ARCHITECTURE.md, checked from the source.

Every ``import`` and ``from ... import`` statement of the three packages counts, at module level or
inside a function (lazy imports), with no exemptions; only imports under ``if TYPE_CHECKING:``
are left out of the cycle check (rule 5), since they never run. Rule 2 is also checked at run
time: ``import kinematics`` in a fresh interpreter must not load ``torch_gpdm``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from dataclasses import dataclass
from importlib.metadata import packages_distributions
from pathlib import Path

import pytest

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("capture", "kinematics", "torch_gpdm")
#: the module of ``capture`` that ``kinematics`` may read (rule 2): the marker-trajectory type and files
MARKER_FILE_MODULE = "capture.files"


@dataclass(frozen=True)
class Import:
    """One imported module, as seen in ``source`` (a dotted module name of ours) at ``line``."""

    source: str
    target: str  # the dotted module (or package) imported
    names: tuple[str, ...]  # the names taken from it by ``from ... import``
    line: int
    type_checking: bool  # under ``if TYPE_CHECKING:``


def _module_name(path: Path) -> tuple[str, bool]:
    parts = path.relative_to(ROOT).with_suffix("").parts
    is_package = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_package else parts), is_package


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for path in sorted((ROOT / package).rglob("*.py")):
            out[_module_name(path)[0]] = path
    return out


MODULES = _modules()


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports_of(name: str, path: Path) -> list[Import]:
    tree = ast.parse(path.read_text(), filename=str(path))
    _, is_package = _module_name(path)
    found: list[Import] = []

    def visit(node: ast.AST, type_checking: bool) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.body:
                visit(child, True)
            for child in node.orelse:
                visit(child, type_checking)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append(Import(name, alias.name, (), node.lineno, type_checking))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_package else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = tuple(alias.name for alias in node.names)
            submodules = [n for n in names if f"{target}.{n}" in MODULES]
            for sub in submodules:  # ``from package import module``
                found.append(Import(name, f"{target}.{sub}", (), node.lineno, type_checking))
            rest = tuple(n for n in names if n not in submodules)
            if rest or not submodules:
                found.append(Import(name, target, rest, node.lineno, type_checking))
        for child in ast.iter_child_nodes(node):
            visit(child, type_checking)

    visit(tree, False)
    return found


IMPORTS = [imp for name, path in MODULES.items() for imp in _imports_of(name, path)]


def _ours(imp: Import) -> bool:
    return imp.target.split(".")[0] in PACKAGES


def _within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def _where(imp: Import) -> str:
    return f"{MODULES[imp.source].relative_to(ROOT)}:{imp.line} imports {imp.target}"


def test_the_checks_see_the_packages_and_their_lazy_imports():
    assert {"capture.files", "kinematics.dh", "torch_gpdm.model", "torch_gpdm.app.cli.main",
            "torch_gpdm.tracking.filters", "torch_gpdm.mcmc.hmc"} <= set(MODULES)
    lazy = [imp for imp in IMPORTS if imp.source == "torch_gpdm.app.pipeline.stages" and _ours(imp)]
    assert any(_within(imp.target, "kinematics") for imp in lazy), "function-level imports must be seen"


def test_rule1_capture_imports_no_other_package():
    bad = [_where(imp) for imp in IMPORTS if _within(imp.source, "capture") and _ours(imp)
           and not _within(imp.target, "capture")]
    assert not bad, "capture imports another package of ours:\n" + "\n".join(bad)


def test_rule2_kinematics_reads_only_the_marker_file_module():
    bad = [_where(imp) for imp in IMPORTS if _within(imp.source, "kinematics") and _ours(imp)
           and not _within(imp.target, "kinematics") and imp.target != MARKER_FILE_MODULE]
    assert not bad, f"kinematics may import only {MARKER_FILE_MODULE} of the other packages:\n" + "\n".join(bad)


def test_rule2_import_kinematics_does_not_load_torch_gpdm():
    code = "import sys, kinematics; print(','.join(sorted(m for m in sys.modules if m.split('.')[0] == 'torch_gpdm')))"
    result = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, cwd=ROOT,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "", f"import kinematics loads {result.stdout.strip()}"


def test_rule3_the_core_imports_neither_kinematics_nor_capture_nor_the_app():
    bad = [_where(imp) for imp in IMPORTS if _within(imp.source, "torch_gpdm")
           and not _within(imp.source, "torch_gpdm.app") and _ours(imp)
           and not (_within(imp.target, "torch_gpdm") and not _within(imp.target, "torch_gpdm.app"))]
    assert not bad, "the core of torch_gpdm reaches outside itself:\n" + "\n".join(bad)


def test_rule3_mcmc_knows_only_log_densities():
    allowed = ("torch_gpdm.mcmc", "torch_gpdm.errors")
    bad = [_where(imp) for imp in IMPORTS if _within(imp.source, "torch_gpdm.mcmc") and _ours(imp)
           and not any(_within(imp.target, a) for a in allowed)]
    assert not bad, "torch_gpdm.mcmc imports GPDM code:\n" + "\n".join(bad)


def test_rule3_tracking_knows_no_skeleton_or_camera():
    # The core rule already keeps kinematics, capture and the app out; the names must stay out too.
    bad = []
    for name, path in MODULES.items():
        if _within(name, "torch_gpdm.tracking"):
            text = path.read_text()
            bad += [f"{path.relative_to(ROOT)} names {word}" for word in ("KinematicTree", "CameraRig", "bat_wing",
                                                                      "SkeletonMeasurement", "CameraMeasurement")
                    if word in text]
    assert not bad, "\n".join(bad)


def test_rule4_the_pipeline_never_uses_the_command_line():
    bad = [_where(imp) for imp in IMPORTS if _within(imp.source, "torch_gpdm.app.pipeline")
           and _within(imp.target, "torch_gpdm.app.cli")]
    assert not bad, "\n".join(bad)


def test_rule4_the_model_imports_its_parts_not_the_reverse():
    # (an import under TYPE_CHECKING, for annotations, never runs and so closes no cycle)
    parts = ("torch_gpdm.training", "torch_gpdm.predict", "torch_gpdm.checkpoint")
    bad = [_where(imp) for imp in IMPORTS if imp.source in parts and imp.target == "torch_gpdm.model"
           and not imp.type_checking]
    assert not bad, "\n".join(bad)


def _cycle() -> list[str] | None:
    graph: dict[str, set[str]] = {name: set() for name in MODULES}
    for imp in IMPORTS:
        if imp.type_checking or imp.target not in MODULES or imp.target == imp.source:
            continue
        graph[imp.source].add(imp.target)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_rule5_no_import_cycles():
    cycle = _cycle()
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_rule5_the_cycle_check_can_fail():
    MODULES["fake.a"], MODULES["fake.b"] = MODULES["torch_gpdm.model"], MODULES["torch_gpdm.training"]
    IMPORTS.extend([Import("fake.a", "fake.b", (), 1, False), Import("fake.b", "fake.a", (), 1, False)])
    try:
        assert _cycle() in (["fake.a", "fake.b", "fake.a"], ["fake.b", "fake.a", "fake.b"])
    finally:
        del MODULES["fake.a"], MODULES["fake.b"]
        del IMPORTS[-2:]


def test_rule5_no_private_names_across_modules():
    bad = [f"{_where(imp)}: {', '.join(n for n in imp.names if n.startswith('_') and not n.startswith('__'))}"
           for imp in IMPORTS if _ours(imp) and imp.target != imp.source
           and any(n.startswith("_") and not n.startswith("__") for n in imp.names)]
    assert not bad, "private names imported across modules:\n" + "\n".join(bad)


def _declared() -> tuple[set[str], set[str]]:
    """(distributions the package requires, those of its optional extras), normalised."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(requirements) -> set[str]:
        out = set()
        for requirement in requirements:
            name = requirement.split(";")[0]
            for stop in "<>=!~[ ":
                name = name.split(stop)[0]
            out.add(name.strip().lower().replace("_", "-"))
        return out

    extras = set()
    for requirements in project.get("optional-dependencies", {}).values():
        extras |= names(requirements)
    return names(project["dependencies"]), extras


def _guarded(path: Path, line: int) -> bool:
    """Whether the import at ``line`` sits in a ``try`` whose handler catches ImportError."""
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
                getattr(child, "lineno", -1) == line for stmt in node.body for child in ast.walk(stmt)):
            caught = {getattr(h.type, "id", None) for h in node.handlers}
            if caught & {"ImportError", "ModuleNotFoundError"}:
                return True
    return False


def test_rule6_every_third_party_import_is_declared():
    required, extras = _declared()
    distributions = {top: {d.lower().replace("_", "-") for d in dists}
                     for top, dists in packages_distributions().items()}
    missing, unguarded = [], []
    for imp in IMPORTS:
        top = imp.target.split(".")[0]
        if not top or top in PACKAGES or top in sys.stdlib_module_names or top == "__future__":
            continue
        if imp.type_checking:
            missing.append(f"{_where(imp)} (under TYPE_CHECKING: still a name a reader must install to check)")
            continue
        provided = distributions.get(top, {top.replace("_", "-")})
        if provided & required:
            continue
        if top == "tomli" and sys.version_info >= (3, 11):
            continue  # the Python 3.10 branch of the TOML policy (declared with a marker)
        if provided & extras:
            if not _guarded(MODULES[imp.source], imp.line):
                unguarded.append(f"{_where(imp)} (extra {sorted(provided & extras)} without an ImportError guard)")
            continue
        missing.append(f"{_where(imp)} (not a declared dependency)")
    assert not missing and not unguarded, "\n".join(missing + unguarded)


@pytest.mark.parametrize("package", PACKAGES)
def test_public_api_is_listed_in_all(package):
    """Each ``__init__`` lists in ``__all__`` every public name it imports, and only names it has."""
    for name, path in MODULES.items():
        if not (_within(name, package) and path.name == "__init__.py"):
            continue
        tree = ast.parse(path.read_text())
        imported = {alias.asname or alias.name for node in tree.body if isinstance(node, ast.ImportFrom)
                    and node.module != "__future__" for alias in node.names}
        defined = {t.id for node in tree.body if isinstance(node, ast.Assign) for t in node.targets
                   if isinstance(t, ast.Name)}
        defined |= {node.name for node in tree.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
        listed = next((ast.literal_eval(node.value) for node in tree.body if isinstance(node, ast.Assign)
                       and any(getattr(t, "id", "") == "__all__" for t in node.targets)), None)
        submodules = {m.rsplit(".", 1)[-1] for m in MODULES if "." in m and m.rsplit(".", 1)[0] == name}
        public = {n for n in imported if not n.startswith("_")}
        if not public and listed is None:
            continue
        assert listed is not None, f"{path.relative_to(ROOT)} imports {sorted(public)} but has no __all__"
        assert public <= set(listed), f"{path.relative_to(ROOT)}: not in __all__: {sorted(public - set(listed))}"
        lacking = set(listed) - imported - defined - submodules
        assert not lacking, f"{path.relative_to(ROOT)}: __all__ lists names it lacks: {sorted(lacking)}"
