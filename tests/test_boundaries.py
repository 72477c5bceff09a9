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
