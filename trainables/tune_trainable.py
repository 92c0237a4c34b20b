"""The Ray Tune trainable around the PPO core: trial params in, metrics and checkpoints out.

The only trainable code that imports Ray. A trial's params are flat config names (docs/metrics.md) plus
three trainable-level keys:

- ``preset``: ``paper`` (default) or ``tuned``: the base settings for ``env_id`` and p (``None`` for an
  environment without a preset: then the PPOConfig defaults are the base);
- ``companions``: ``{"<p>": {key: value}}``: settings chosen per p (the threshold stage's "best companion
  settings" from the tune stage), applied over the preset for the trial's p;
- ``report_every_steps``: env steps per Tune iteration, rounded up to whole PPO updates (default 0: one
  update per iteration). Every update's metrics are still reported, in the result's ``history`` list;
  the top-level metrics of a result are those of its last update, except ``eval_return``: it is the
  trainer's latest evaluation (``last_eval_return``), present in every result because ASHA and the
  searcher read it at every report, while a row holds it only in the updates that evaluated.

Why batch updates per report: a Tune iteration is a round trip through the driver (result processing,
callbacks, the MLflow logger). On CartPole an update lasts about 60-80 ms; with a report per update a
trial spent 3.9% of its time between steps here, with a report every 8 updates 1.1%
(benchmarks/scaling.py). The batch is a fixed number of updates, not a duration, so a trial's reports,
and so ASHA's decisions and checkpoints, do not depend on timing.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch
from ray import tune

from trainables.ppo.config import PPOConfig, make_config
from trainables.ppo.presets import PAPER_ENVS, PRESETS
from trainables.ppo.trainer import PPOTrainer

HISTORY = "history"
"""Result key: the metrics of every update since the previous report, oldest first."""
STATE_FILE = "ppo_state.pt"


def p_key(p: float) -> str:
    """The ``companions`` key of fraction p (``f"{p:g}"``: 0.75 -> "0.75", 1.0 -> "1")."""
    return f"{float(p):g}"


def updates_per_report(report_every_steps: int, rollout_steps: int) -> int:
    """PPO updates per Tune iteration: ``report_every_steps`` rounded up to whole rollouts, at least 1."""
    return max(1, math.ceil(report_every_steps / rollout_steps))


def resolve_config(params: dict[str, Any]) -> PPOConfig:
    """The full PPOConfig of a trial: preset(env_id, p, method), then companions[p], then params.

    Raises ConfigError naming the closest valid key for an unknown key (``make_config`` checks the
    merged settings, companions included).
    """
    params = dict(params)
    preset = params.pop("preset", "paper")
    companions = params.pop("companions", None) or {}
    params.pop("report_every_steps", None)
    env_id = params.get("env_id", PPOConfig.env_id)
    p = float(params.get("subsample_fraction", 1.0))
    if preset is None:
        resolved: dict[str, Any] = {}
    elif preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is not one of {', '.join(sorted(PRESETS))} or None")
    elif env_id not in PAPER_ENVS:
        raise ValueError(f"preset={preset!r} has no settings for env '{env_id}' (it has "
                         f"{', '.join(PAPER_ENVS)}); use preset=None and give the settings")
    else:
        resolved = PRESETS[preset](env_id, p, params.get("method"))
    resolved.update(companions.get(p_key(p), {}))
    resolved.update(params)
    return make_config(resolved)


class PPOTrainable(tune.Trainable):
    """Runs PPO updates per Tune iteration; saves and restores the core's full state."""

    def setup(self, config: dict[str, Any]) -> None:
        self._build(config)

    def reset_config(self, new_config: dict[str, Any]) -> bool:
        """Reuse this actor for another trial (Tune's ``reuse_actors``): no new process, no re-import."""
        self.trainer.close()
        self._build(new_config)
        return True

    def _build(self, config: dict[str, Any]) -> None:
        # Unknown keys raise here, which fails the trial with the message naming the key.
        self.ppo_config = resolve_config(config)
        self.updates_per_report = updates_per_report(int(config.get("report_every_steps", 0)),
                                                     self.ppo_config.rollout_steps)
        cpus = 1
        resources = getattr(self, "trial_resources", None)
        if resources is not None:
            cpus = max(1, int(math.floor(resources.required_resources.get("CPU", 1))))
        # One torch thread per CPU the trial holds, so concurrent trials do not oversubscribe cores.
        torch.set_num_threads(cpus)
        self.trainer = PPOTrainer(self.ppo_config)

    def step(self) -> dict[str, Any]:
        history: list[dict[str, float]] = []
        while not self.trainer.done and len(history) < self.updates_per_report:
            history.append(self.trainer.train_iteration())
        result: dict[str, Any] = dict(history[-1])
        result["eval_return"] = self.trainer.last_eval_return
        result[HISTORY] = history
        result["done"] = self.trainer.done
        return result

    def save_checkpoint(self, checkpoint_dir: str) -> None:
        torch.save(self.trainer.state_dict(), Path(checkpoint_dir) / STATE_FILE)

    def load_checkpoint(self, checkpoint: str | dict | None) -> None:
        state = torch.load(Path(str(checkpoint)) / STATE_FILE, weights_only=False)
        self.trainer.load_state_dict(state)

    def cleanup(self) -> None:
        self.trainer.close()
