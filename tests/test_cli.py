"""The standalone command: JSON lines that hold exactly the trainer's rows; bad input is a clear error."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from trainables.ppo import metrics as M
from trainables.ppo.__main__ import main
from trainables.ppo.config import make_config
from trainables.ppo.presets import paper_preset
from trainables.ppo.learner import make_learner


def cli_rows(tmp_path: Path, *args: str) -> list[dict]:
    out = tmp_path / "m.jsonl"
    assert main([*args, "--metrics-out", str(out), "--quiet"]) == 0
    return [json.loads(line) for line in out.read_text().splitlines()]


def trainer_rows(params: dict) -> list[dict]:
    """The rows of the learner a study's trial uses for this config (the CLI trains with it too)."""
    learner = make_learner([make_config(params)])
    rows = []
    while not learner.done:
        rows.append(learner.train_iteration()[0])
    learner.close()
    return rows


def without_sps(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k != M.SPS} for row in rows]


@pytest.mark.parametrize(("args", "overrides"), [
    (("--subsample-fraction", "0.75"), {}),
    (("--method", "steps_matched", "--subsample-fraction", "0.75", "--gradient-diagnostics"),
     {"gradient_diagnostics": True}),
    (("--no-truncation-bootstrap",), {"truncation_bootstrap": False}),
], ids=["subsample", "steps_matched with diagnostics", "no truncation bootstrap"])
def test_json_lines_hold_exactly_the_trainers_rows(tmp_path: Path, args: tuple, overrides: dict) -> None:
    rows = cli_rows(tmp_path, "CartPole-v1", *args, "--total-steps", "4200", "--seed", "1")
    method = "steps_matched" if "steps_matched" in args else None
    p = 0.75 if "0.75" in args else 1.0
    expected = trainer_rows(paper_preset("CartPole-v1", p, method) | {"total_steps": 4200, "seed": 1} | overrides)
    assert without_sps(rows) == without_sps(expected)
    assert all(list(row) == [m for m in M.METRIC_NAMES if m in row] for row in rows)
    # eval_interval 10,000 > the budget: the first and the last update evaluate, the second does not.
    assert [M.EVAL_RETURN in row for row in rows] == [True, False, True]
    assert all(set(M.GRADIENT_DIAGNOSTICS) <= set(row) for row in rows) == bool(overrides.get("gradient_diagnostics"))


def test_skip_k_keeps_working(tmp_path: Path) -> None:
    k2 = cli_rows(tmp_path, "CartPole-v1", "--method", "skip_k", "--skip-k", "2", "--total-steps", "1400")
    k3 = cli_rows(tmp_path, "CartPole-v1", "--method", "skip_k", "--total-steps", "1400")  # K = 3 by default
    # Every K-th step plus each episode's first and last (about 64 short episodes in 1400 random steps).
    assert 700 <= k2[0]["kept_transitions"] <= 700 + 2 * 70
    assert 1400 // 3 <= k3[0]["kept_transitions"] < k2[0]["kept_transitions"]


def test_progress_lines(capsys) -> None:
    assert main(["CartPole-v1", "--total-steps", "2800", "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    assert "[ 50.0%] steps     1400" in printed and "[100.0%] steps     2800" in printed
    assert "kl_after" in printed and "final eval_return" in printed


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "trainables.ppo", *args], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1])


def test_bad_values_are_errors_without_traceback() -> None:
    bad_p = run_cli("CartPole-v1", "--subsample-fraction", "1.5")
    assert bad_p.returncode == 2 and "subsample_fraction=1.5 must be in (0, 1]" in bad_p.stderr
    bad_env = run_cli("Pong-v0")
    assert bad_env.returncode == 2 and "no paper preset for env 'Pong-v0'" in bad_env.stderr
    tiny_p = run_cli("CartPole-v1", "--subsample-fraction", "0.01")
    assert tiny_p.returncode == 2 and "smaller than minibatch_size=96" in tiny_p.stderr
    for result in (bad_p, bad_env, tiny_p):
        assert "Traceback" not in result.stderr
