"""The package layering of docs/architecture.md holds: no upward imports, no import cycles, and
the flight side loads nothing that simulates or trains."""

from __future__ import annotations

import ast
import socket
import subprocess
import sys
from pathlib import Path

import networkx as nx

ROOT = Path(__file__).resolve().parents[2]
# a package may import from its own level's package and from lower levels only (sil and training
# share a level and import neither each other)
LAYERS = {
    "world_model": 0,
    "fleet_brain": 1,
    "planning": 2,
    "wire": 1,
    "policy_runtime": 2,
    "evaluation": 3,
    "sil": 4,
    "training": 4,
    "benchmarks": 5,
    "lbdsil": 6,
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    path = ROOT / name.replace(".", "/")
    return path.with_suffix(".py").exists() or (path / "__init__.py").exists()


def _import_graph() -> nx.DiGraph:
    """Every import between the project's modules, including the ones inside functions."""
    g = nx.DiGraph()
    for pkg in LAYERS:
        for path in (ROOT / pkg).rglob("*.py"):
            mod = _module_name(path)
            g.add_node(mod)
            is_pkg = path.name == "__init__.py"
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.Import):
                    targets = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    if node.level:
                        base = mod.split(".")
                        base = base[: len(base) - node.level + (1 if is_pkg else 0)]
                        prefix = ".".join(base + ([node.module] if node.module else []))
                    else:
                        prefix = node.module or ""
                    # `from pkg import name` names a submodule or something defined in pkg
                    targets = [f"{prefix}.{a.name}" if _is_module(f"{prefix}.{a.name}") else prefix for a in node.names]
                else:
                    continue
                for t in targets:
                    if t.split(".")[0] in LAYERS:
                        g.add_edge(mod, t)
    return g.subgraph([n for n in g if _is_module(n)]).copy()


def test_no_package_imports_a_higher_or_sibling_layer():
    g = _import_graph()
    bad = [(a, b) for a, b in g.edges if (pa := a.split(".")[0]) != (pb := b.split(".")[0]) and LAYERS[pb] >= LAYERS[pa]]
    assert not bad, f"upward or sideways imports: {bad}"


def test_the_graph_is_real_and_has_no_import_cycles():
    g = _import_graph()
    # the check sees the imports it should (so that it could fail)
    assert g.has_edge("policy_runtime.process", "wire.link")
    assert g.has_edge("sil.world", "world_model.metrics")
    assert g.has_edge("policy_runtime.fleet_runtime", "fleet_brain.driver")
    cycles = list(nx.simple_cycles(g))
    assert not cycles, f"import cycles: {cycles[:5]}"


def test_the_runtime_process_loads_no_simulator_training_code_or_torch():
    """Nor the RL env and its rewards (world_model exports them lazily), nor the yardsticks' searches
    (`planning`: the runtime flies the fleet brain, `fleet_brain`)."""
    code = (
        "import sys, policy_runtime.process, policy_runtime.fleet_artifact, policy_runtime.artifact\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('sil', 'training', 'evaluation', 'planning', 'torch',"
        " 'matplotlib', 'numba', 'llvmlite') or m in ('world_model.env', 'world_model.rewards'))\n"
        "import world_model\nassert world_model.BatchedEnv.__name__ == 'BatchedEnv'   # there when asked for\n"
        "print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"the runtime process loaded {out.stdout.strip()}"


def test_a_running_runtime_loads_no_numba():
    """`lbdsil runtime` with the flat policy (jit auto = python): the console script, the warm-up
    (encoder and actor) and the loop run without numba. (The fleet policy with a plan file:
    tests/policy_runtime/test_plan_runtime.py.)"""
    with socket.socket() as s:  # nobody listens there: the runtime starts, finds no world, leaves
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    code = (
        "import sys\nfrom lbdsil.cli import main\n"
        "rc = main(['runtime', '--policy', 'policies/paper_mappo_tm.lbdpolicy', '--sysid', '1', '--connect', "
        f"'tcp/127.0.0.1:{port}', '--session', 'layering', '--max-wall', '1'])\n"
        "print(rc, sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite', 'torch'))[:3])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout + out.stderr
