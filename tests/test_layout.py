"""The package's layout holds: its import graph has no cycle, and what the product runs
(the CLI's jobs, Blender's tasks, inference) never imports the evaluation or training
modules, nor torch on the CPU."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
APART = ("triflow.evaluation", "triflow.training", "triflow.triflow_addon.dev")


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = ["triflow", *rel.parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> set[str]:
    """The package modules ``path`` imports, at any depth of its code (lazy imports too)."""
    mod = _module(path)
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.level:
            base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
            target = ".".join(base + ([node.module] if node.module else []))
            names = [target] + [f"{target}.{a.name}" for a in node.names]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("triflow"):
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names if a.name.startswith("triflow")]
        else:
            continue
        out.update(names)
    return out


def _graph() -> dict[str, set[str]]:
    files = [p for p in ROOT.rglob("*.py")
             if not any(part in {"tests", "tools", "out", ".venv", "build"} or part.startswith(".")
                        for part in p.relative_to(ROOT).parts)]
    mods = {_module(p): p for p in files}
    # a module's own packages are initialised before it runs: an edge to one is no cycle
    return {m: {t for t in _imports(p) if t in mods and t != m and not m.startswith(t + ".")}
            for m, p in mods.items()}


def test_no_import_cycle():
    graph = _graph()
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                raise AssertionError(" → ".join(stack[stack.index(t):] + [t]))
            if t not in state:
                visit(t, stack + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def test_product_modules_never_import_evaluation_or_training():
    graph = _graph()
    product = [m for m in graph if not m.startswith(APART)]
    bad = {m: sorted(t for t in graph[m] if t.startswith(APART)) for m in product}
    assert not {m: t for m, t in bad.items() if t}


def test_a_job_loads_no_training_module_and_no_torch():
    code = """
import sys, numpy as np
from triflow.examples import beveled_cube, sculpted
from triflow.tasks import run_task
V, F = sculpted(*beveled_cube(), subdivisions=2, seed=0)
r = run_task("retopo", {"faces": 200, "resolution": 64, "device": "cpu", "weights": "draft"}, {"V": V, "F": F})
assert len(r["F"]) >= 4
print(sorted(m for m in sys.modules if m.startswith(("triflow.training", "triflow.evaluation", "torch"))))
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"
