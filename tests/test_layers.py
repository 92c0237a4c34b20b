"""The layers of docs/architecture.md: what the core, the statistics and the Ray-free modules may import."""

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
], ids=["core", "trial_config", "analysis-statistics", "spec-and-state"])
def test_layer_imports(paths: list[Path], forbidden: tuple[str, ...]) -> None:
    assert paths and all(p.exists() for p in paths)
    assert offending(paths, forbidden) == []
