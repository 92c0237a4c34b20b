"""The layers of docs/architecture.md: what the core, the statistics and the Ray-free modules may import,
the one-way order of the packages (study -> analysis -> records -> trainables) and no import circle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported(path: Path) -> set[str]:
    """Top-level and dotted names a module imports anywhere in it (functions included)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


def offending(paths: list[Path], forbidden: tuple[str, ...]) -> list[str]:
    out = []
    for path in paths:
        for name in imported(path):
            if any(name == f or name.startswith(f + ".") for f in forbidden):
                out.append(f"{path.relative_to(ROOT)} imports {name}")
    return out


CORE = sorted((ROOT / "trainables" / "ppo").glob("*.py"))


@pytest.mark.parametrize(("paths", "forbidden"), [
    (CORE, ("ray", "mlflow", "optuna", "study", "trainables.tune_trainable", "trainables.trial_config")),
    ([ROOT / "trainables" / "trial_config.py"], ("ray", "mlflow", "optuna", "study", "trainables.tune_trainable")),
    ([ROOT / "analysis" / f"{m}.py" for m in ("model", "margins", "statistics", "criteria", "walk", "summary",
                                                   "mechanism")],
     ("ray", "mlflow", "optuna", "torch", "matplotlib", "trainables.tune_trainable", "study.tracking")),
    ([ROOT / "study" / "spec.py", ROOT / "study" / "state.py"], ("ray", "mlflow", "optuna")),
    (sorted((ROOT / "records").glob("*.py")), ("ray", "optuna", "torch", "matplotlib", "analysis", "study")),
    (sorted((ROOT / "analysis").glob("*.py")), ("ray", "optuna", "study")),
], ids=["core", "trial_config", "analysis-statistics", "spec-and-state", "records", "analysis"])
def test_layer_imports(paths: list[Path], forbidden: tuple[str, ...]) -> None:
    assert paths and all(p.exists() for p in paths)
    assert offending(paths, forbidden) == []


PACKAGES = ("trainables", "records", "analysis", "study")
"""Lowest first: a module may import its own package and those before it, never one after it."""


def package_modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the four packages (a package's ``__init__`` by its name)."""
    out = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def module_imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """The package modules ``path`` imports, anywhere in it (functions included): ``from a.b import c``
    names the module ``a.b.c`` when there is one, else ``a.b``."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            subs = [f"{node.module}.{alias.name}" for alias in node.names]
            targets = [s for s in subs if s in modules] or [node.module]
            if len(targets) < len(subs) and targets != [node.module]:
                targets.append(node.module)  # names from the package itself beside its submodules
        else:
            continue
        for name in targets:
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name:
                found.add(name)
    return found


def import_graph() -> dict[str, set[str]]:
    modules = package_modules()
    return {name: module_imports(path, modules) - {name} for name, path in modules.items()}


def test_packages_import_one_way() -> None:
    graph = import_graph()
    rank = {p: i for i, p in enumerate(PACKAGES)}
    upward = [f"{m} imports {d}" for m, deps in sorted(graph.items()) for d in sorted(deps)
              if rank[d.split(".")[0]] > rank[m.split(".")[0]]]
    assert upward == []
    # The record layer is the one both upper layers read the study's record through.
    for upper in ("analysis", "study"):
        assert any(d.startswith("records") for m, deps in graph.items() if m.startswith(upper) for d in deps)


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected groups of more than one module (Tarjan's algorithm, iteratively)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                group = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    group.append(member)
                    if member == node:
                        break
                if len(group) > 1:
                    found.append(sorted(group))
    return found


def test_circles_finds_a_planted_circle() -> None:
    # Positive control of the detector: a -> b -> c -> a is found, d hanging off it is not part of it.
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle() -> None:
    assert circles(import_graph()) == []


STAGE_LEVELS = {"study.stages.common": 0, "study.stages.recovery": 1, "study.stages.tune": 2,
                "study.stages.threshold": 2}
"""The stage modules, lowest first (the two stages side by side): a module imports only lower ones."""


def test_stage_modules_import_downward_and_not_the_facade() -> None:
    graph = import_graph()
    assert {m for m in graph if m.startswith("study.stages.")} == set(STAGE_LEVELS)
    sideways_or_up = [f"{m} imports {d}" for m, level in STAGE_LEVELS.items() for d in sorted(graph[m])
                      if STAGE_LEVELS.get(d, -1) >= level]
    assert sideways_or_up == []
    # ``study.stages`` only re-exports for outside callers; the packages import the modules themselves.
    assert sorted(m for m, deps in graph.items() if "study.stages" in deps) == []


def test_stage_modules_are_each_readable_in_one_sitting() -> None:
    lengths = {p.name: len(p.read_text().splitlines()) for p in (ROOT / "study" / "stages").glob("*.py")}
    assert len(lengths) == len(STAGE_LEVELS) + 1  # and the package's __init__
    assert {name: n for name, n in lengths.items() if n > 400} == {}
