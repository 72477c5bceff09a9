"""perception/ runs on field logs (never imports sim/ or pipeline/); pipeline/ uses only sim's public API."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imports(pkg: str):
    for path in (ROOT / pkg).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                for a in node.names:
                    yield path, a.name
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                yield path, node.module


def top(name: str) -> str:
    return name.split(".")[0]


def test_perception_never_imports_sim_or_pipeline():
    bad = [(p.name, m) for p, m in imports("perception") if top(m) in ("sim", "pipeline")]
    assert not bad, bad


def test_pipeline_uses_only_the_public_sim_api():
    bad = [(p.name, m) for p, m in imports("pipeline") if top(m) == "sim" and m != "sim"]
    assert not bad, bad


def test_sim_never_imports_pipeline():
    bad = [(p.name, m) for p, m in imports("sim") if top(m) == "pipeline"]
    assert not bad, bad


def test_the_checker_sees_imports():
    # guard against a vacuous pass: the walker must find perception's real imports
    found = {m for _, m in imports("perception")}
    assert "numpy" in found and "perception.machine" in found


def private_reaches(pkg: str):
    """`obj._name` on anything but self/cls, and `from m import _name` of the project's own modules."""
    for path in (ROOT / pkg).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__"):
                if not (isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
                    yield path.name, node.lineno, node.attr
            elif isinstance(node, ast.ImportFrom) and node.module and top(node.module) in ("sim", "perception",
                                                                                             "pipeline", "models"):
                for a in node.names:
                    if a.name.startswith("_"):
                        yield path.name, node.lineno, a.name


def test_no_module_reaches_another_modules_private_names():
    bad = [r for pkg in ("sim", "perception", "pipeline") for r in private_reaches(pkg)]
    assert not bad, bad


def test_the_private_name_checker_sees_a_reach(tmp_path):
    pkg = tmp_path / "probe"
    pkg.mkdir()
    (pkg / "m.py").write_text("from sim.world import _warnings\nx = other._hidden\ny = self._fine\n")
    global ROOT
    saved, ROOT = ROOT, tmp_path
    try:
        found = sorted(name for _, _, name in private_reaches("probe"))
    finally:
        ROOT = saved
    assert found == ["_hidden", "_warnings"]
