"""The standalone command: JSON lines that hold exactly the trainer's rows; bad input is a clear error."""

import dataclasses
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import pytest

from trainables.ppo import metrics as M
from trainables.ppo.__main__ import build_params, build_parser, main
from trainables.ppo.batched import SeedBatchTrainer
from trainables.ppo.config import PPOConfig, make_config
from trainables.ppo.learner import make_learner
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer
from trainables.trial_config import resolve_config, standalone_command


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
    always = {M.GRAD_NOISE_TRACE, M.GRAD_NOISE_SIGNAL, M.GRAD_COSINE_LEAVE_ONE_OUT, M.GRAD_COSINE_RANDOM_PAIRS}
    assert all(always <= set(row) for row in rows) == bool(overrides.get("gradient_diagnostics"))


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


def params_of(*argv: str) -> dict:
    """The config names the command line ``python -m trainables.ppo ARGV`` trains with."""
    return build_params(build_parser().parse_args(list(argv)))


def config_of_command(command: str) -> PPOConfig:
    """The config that a ``standalone_command`` line trains, read as the shell and the CLI read it."""
    words = shlex.split(command)
    assert words[:3] == ["python", "-m", "trainables.ppo"]
    return make_config(params_of(*words[3:]))


@pytest.mark.parametrize("params", [
    # A p drawn from a uniform domain has more digits than p_key's 6 significant ones.
    {"env_id": "Hopper-v5", "subsample_fraction": 0.7234567891, "settings_p": 1.0, "seed": 2},
    {"env_id": "CartPole-v1", "subsample_fraction": 0.6180339887498949, "method": "steps_matched",
     "seed": 7, "total_steps": 2800, "gradient_diagnostics": True, "truncation_bootstrap": False,
     "optimizer": "adam", "ent_coef_end": 0.001, "anneal_lr": True},
    {"env_id": "CartPole-v1", "preset": None, "method": "random_skip_k", "skip_k": 2, "seed": 11,
     "log_std_init": -1.25, "normalize_observations": True},
], ids=["hopper uniform p", "cartpole steps_matched with options", "no preset, Method 2"])
def test_standalone_command_rebuilds_exactly_the_trials_config(params: dict) -> None:
    config = resolve_config(params)
    command = standalone_command(config, params.get("preset", "paper"))
    assert config_of_command(command) == config, command


def test_set_comes_last_and_wins_over_the_options() -> None:
    assert params_of("CartPole-v1", "--set", "seed=3")["seed"] == 3
    assert params_of("CartPole-v1", "--seed", "5", "--set", "seed=3")["seed"] == 3
    assert params_of("CartPole-v1", "--seed", "5")["seed"] == 5
    assert "seed" not in params_of("CartPole-v1")  # PPOConfig's default, 0
    given = params_of("CartPole-v1", "--method", "skip_k", "--skip-k", "2", "--total-steps", "2800",
                      "--gradient-diagnostics", "--no-truncation-bootstrap", "--set", "skip_k=4",
                      "--set", "total_steps=4200", "--set", "gradient_diagnostics=false",
                      "--set", "truncation_bootstrap=true")
    assert (given["skip_k"], given["total_steps"], given["gradient_diagnostics"],
            given["truncation_bootstrap"]) == (4, 4200, False, True)
    assert params_of("CartPole-v1", "--set", "optimizer=adam")["optimizer"] == "adam"  # a string key


@pytest.mark.parametrize(("argv", "message"), [
    (("--set", "anneal_lr=False"), r"'False' is not a JSON value; --set needs JSON values, e.g. "
                                   r"--set anneal_lr=false"),
    (("--set", "ent_coef_end=None"), r"e.g. --set ent_coef_end=null"),
    (("--set", "gamma=0.99x"), r"'0.99x' is not a JSON value"),
    (("--set", 'gamma="0.99"'), r"gamma='0.99' \(str\) is not allowed: gamma must be a finite number"),
    (("--set", "method=skip_k"), r"method chooses the preset's settings; give it as --method"),
    (("--set", "subsample_fraction=0.5"), r"give it as --subsample-fraction"),
    (("--set", "gama=0.9"), r"unknown config key 'gama'; did you mean 'gamma'"),
], ids=["Python bool", "Python None", "not JSON", "JSON string for a number", "method", "p", "unknown key"])
def test_bad_set_values_are_one_error_line(capsys, argv: tuple, message: str) -> None:
    assert main(["CartPole-v1", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert re.search(message, err), err


def test_a_learner_that_cannot_be_built_is_an_error_line(capsys, tmp_path: Path) -> None:
    assert main(["NoSuchEnv-v0", "--preset", "none"]) == 2
    assert "error: cannot make environment 'NoSuchEnv-v0'" in capsys.readouterr().err
    assert main(["FrozenLake-v1", "--preset", "none"]) == 2  # a Discrete observation space
    assert "error: FrozenLake-v1: observation space Discrete(16) is a Discrete space; supported: observations: a flat Box" in capsys.readouterr().err
    missing = tmp_path / "no" / "such" / "folder" / "m.jsonl"
    assert main(["CartPole-v1", "--total-steps", "1400", "--metrics-out", str(missing)]) == 2
    assert f"error: --metrics-out {missing}: No such file or directory" in capsys.readouterr().err
    assert not missing.parent.exists()


class ClosingRecorder(gym.Wrapper):
    """A real environment that records that it was closed."""

    closed: list[str] = []

    def close(self) -> None:
        ClosingRecorder.closed.append(self.spec.id if self.spec else "?")
        super().close()


@pytest.mark.parametrize("learner", ["batched", "torch"])
def test_a_refused_environment_is_closed(learner: str) -> None:
    ClosingRecorder.closed = []
    config = make_config({"env_id": "FrozenLake-v1"})
    factory = lambda env_id: ClosingRecorder(gym.make(env_id))  # noqa: E731
    with pytest.raises(ValueError, match="observation space Discrete.16. is a Discrete space; supported: observations: a flat Box"):
        if learner == "batched":
            SeedBatchTrainer([config, dataclasses.replace(config, seed=1)], factory)
        else:
            PPOTrainer(config, factory)
    # Training and evaluation envs; the seed-batched learner evaluates every episode of every member at
    # once, one env per (member, episode).
    expected = 2 + 2 * config.eval_episodes if learner == "batched" else 2
    assert len(ClosingRecorder.closed) == expected
