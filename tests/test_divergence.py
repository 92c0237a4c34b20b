"""Divergence: the first non-finite quantity stops training, is recorded, and its row is kept as it is."""

import dataclasses
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from ray.tune.experiment import Trial

from records import names as N
from study.callbacks import MlflowTrialLogger
from study.tracking import get_or_create_experiment, new_stage_run
from trainables.ppo import metrics as M
from trainables.ppo.__main__ import row_json
from trainables.ppo.config import PPOConfig
from trainables.ppo.presets import paper_preset
from trainables.ppo.trainer import PPOTrainer
from trainables.trial_config import HISTORY

SMALL_HOPPER = {"rollout_steps": 512, "minibatch_size": 64, "update_epochs": 2, "eval_episodes": 1}


def config(env_id: str, **overrides: float) -> PPOConfig:
    params = paper_preset(env_id) | (SMALL_HOPPER if env_id == "Hopper-v5" else {})
    return PPOConfig(**params | {"total_steps": 10 * params["rollout_steps"]} | overrides)


def fields(d: M.Divergence | None) -> tuple | None:
    """A Divergence's fields with its value as text, so that NaN compares equal to NaN."""
    return None if d is None else (*dataclasses.astuple(d)[:3], repr(d.value))


def train_until_done(trainer: PPOTrainer) -> list[dict[str, float]]:
    rows = []
    while not trainer.done:
        rows.append(trainer.train_iteration())
    return rows


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Hopper-v5"])
@pytest.mark.parametrize("lr_name", ["actor_lr", "critic_lr"])
def test_a_huge_learning_rate_diverges_and_stops(env_id: str, lr_name: str) -> None:
    trainer = PPOTrainer(config(env_id, **{lr_name: 1e6}))
    rows = train_until_done(trainer)
    d = trainer.divergence
    assert d is not None and trainer.done and not trainer.budget_spent
    assert 1 <= d.update <= 3 and d.update == len(rows) and d.env_steps == trainer.env_steps
    assert d.env_steps == d.update * trainer.config.rollout_steps and not math.isfinite(d.value)
    assert d.metric in (*M.STEP_QUANTITIES, *M.METRIC_NAMES)
    last = rows[-1]
    if d.metric in M.METRIC_NAMES:
        # The row is returned as it is. A minibatch loss (a step quantity with a row metric's name)
        # makes the row's mean over the steps non-finite too; a row metric is the recorded value itself.
        assert not math.isfinite(last[d.metric])
        if d.metric not in M.STEP_QUANTITIES:
            assert str(last[d.metric]) == str(d.value)
    assert M.EVAL_RETURN not in last  # the diverged update is not evaluated
    assert tuple(last) == tuple(m for m in M.METRIC_NAMES if m in last)
    with pytest.raises(RuntimeError, match=rf"training diverged: {d.metric} = .* at update {d.update} "
                                           rf"\(env_steps={d.env_steps}\); it cannot continue"):
        trainer.train_iteration()
    # A checkpoint keeps it: the restored trainer is done and refuses to go on.
    buffer = io.BytesIO()
    torch.save(trainer.state_dict(), buffer)
    buffer.seek(0)
    restored = PPOTrainer.from_state(torch.load(buffer, weights_only=False))
    assert fields(restored.divergence) == fields(d) and restored.done
    with pytest.raises(RuntimeError, match="training diverged"):
        restored.train_iteration()
    trainer.close()
    restored.close()


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Hopper-v5"])
def test_a_normal_run_never_diverges(env_id: str) -> None:
    trainer = PPOTrainer(config(env_id, seed=3))
    rows = train_until_done(trainer)
    assert trainer.divergence is None and trainer.budget_spent and len(rows) == 10
    assert all(math.isfinite(v) for row in rows for v in row.values())
    with pytest.raises(RuntimeError, match="training is complete: env_steps=.* >= total_steps="):
        trainer.train_iteration()
    trainer.close()


def test_the_first_non_finite_quantity_in_the_fixed_order() -> None:
    trainer = PPOTrainer(PPOConfig(total_steps=2800))
    trainer.env_steps = 2800  # as after the second update
    finite = {M.ENV_STEPS: 2800.0, M.KL: 0.01, M.VALUE_BIAS: 1.0, M.KL_AFTER: 0.01}
    steps = np.ones((5, 4))
    assert trainer.find_divergence(steps, finite) is None
    # Row metrics in METRIC_NAMES order: kl comes before value_bias and kl_after.
    row = finite | {M.KL_AFTER: math.inf, M.VALUE_BIAS: math.nan}
    assert fields(trainer.find_divergence(steps, row)) == (2, 2800, M.VALUE_BIAS, "nan")
    # Step quantities come first, the earliest step first, then its quantities in order.
    steps[3, 2] = math.inf  # step 4's critic loss
    steps[4, 0] = math.nan  # step 5's policy loss
    steps[3, 3] = -math.inf  # step 4's critic grad norm, after its critic loss
    assert fields(trainer.find_divergence(steps, row)) == (2, 2800, M.CRITIC_LOSS, "inf")
    steps[1, 1] = math.nan  # step 2's actor grad norm
    assert trainer.find_divergence(steps, row).metric == M.ACTOR_GRAD_NORM
    trainer.close()


def test_the_diverged_row_reaches_json_and_mlflow_as_it_is(tmp_path: Path) -> None:
    trainer = PPOTrainer(config("CartPole-v1", critic_lr=1e6))
    rows = train_until_done(trainer)
    trainer.close()
    last = rows[-1]
    bad = trainer.divergence.metric
    # The CLI's JSON line: the same keys, the non-finite value kept (json writes NaN / Infinity).
    loaded = json.loads(row_json(last))
    assert list(loaded) == list(last) and str(loaded[bad]) == str(last[bad])
    # The study's MLflow logger on a real sqlite store logs every value of the row.
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri)
    experiment_id = get_or_create_experiment(client, "divergence-test")
    parent = new_stage_run(client, experiment_id, N.STAGE_THRESHOLD, {})
    log = MlflowTrialLogger(uri, experiment_id, parent, N.STAGE_THRESHOLD, (), flush_seconds=0.0)
    trial = Trial("PPO", config={"env_id": "CartPole-v1", "seed": 0}, trial_id="d1", stub=True)
    log.on_trial_start(0, [trial], trial)
    log.on_trial_result(0, [trial], trial, {HISTORY: {"0": rows}, M.ENV_STEPS: last[M.ENV_STEPS]})
    log.flush(wait=True)
    run = client.get_run(log._runs[("d1", 0)])
    assert set(run.data.metrics) == set().union(*rows)  # absent metrics were not invented
    for name, value in last.items():
        stored = client.get_metric_history(run.info.run_id, name)[-1].value
        if math.isnan(value):
            assert math.isnan(stored), name
        elif math.isinf(value):
            # MLflow's SQL store keeps +-inf as +-(largest double) (it sanitises infinities on write).
            assert math.isinf(stored) or abs(stored) == np.finfo(np.float64).max, name
        else:
            assert stored == pytest.approx(value), name
