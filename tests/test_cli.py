"""The standalone command: JSON lines with DESIGN.md's metric names; bad input is a clear error."""

import json
import subprocess
import sys
from pathlib import Path

from trainables.ppo.__main__ import main
from trainables.ppo.metrics import METRIC_NAMES


def test_metrics_out_has_one_object_per_update_with_the_metric_names(tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.jsonl"
    code = main(["CartPole-v1", "--subsample-fraction", "0.75", "--total-steps", "2800", "--seed", "1",
                 "--metrics-out", str(out)])
    assert code == 0
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 2
    # Rows hold metrics in METRIC_NAMES order (docs/metrics.md).
    assert all(tuple(row) == tuple(m for m in METRIC_NAMES if m in row) for row in rows)
    assert rows[-1]["env_steps"] == 2800 and rows[-1]["kept_transitions"] == 1050
    printed = capsys.readouterr().out
    assert "[100.0%] steps     2800" in printed and "final eval_return" in printed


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
