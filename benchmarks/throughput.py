"""Throughput of the PPO learners against the raw environment, run by hand (not CI).

    python benchmarks/throughput.py                                  # five envs, S = 1 2 5 10 (~6 min)
    python benchmarks/throughput.py --cases cartpole hopper --sizes 5 --steps 8400 --raw-seconds 0.2
    python benchmarks/throughput.py --repeats 3                      # the median of 3 runs per case
    python benchmarks/throughput.py --cases hopper --p 1 0.75        # vanilla and Method 3 at p = 0.75

For every environment (paper preset at the given p), measured in this run on this machine, on one core
(one torch thread, one numpy/BLAS thread, as one Tune trial):

- raw: environment steps per second of the registered environment (``gym.make``) with random actions,
  one environment, resets included, no policy; sampled in the learner's process before the first and
  after every training iteration (``--raw-seconds`` each, not counted as training time), so that every
  ratio compares rates taken at the same time (the spread of the samples is printed);
- torch S=1: today's single-seed ``PPOTrainer.train_iteration()``;
- batched S=n: ``SeedBatchTrainer`` training n seeds together: the summed env steps per second of all
  members (n x T per iteration over the iteration's wall time);
- x raw: that rate over the raw rate; x torch: over the torch trainer's rate;
- env layer: the random-action rate of the batched learner's own environment layer for its S members
  (``lockstep.member_envs``: the vectorised CartPole or Acrobot, the MuJoCo lockstep or one gym env per member;
  seeded resets as in training, no policy), summed over the members, over the raw rate. Where the layer
  steps faster than ``gym.make``'s env (the lockstep layers skip gymnasium's per-step Python), the
  learner can exceed 1.0 x raw; x raw over this column is the learner's share of its own env's speed;
- acting / gae / update / eval: the split of the iterations' time (``last_timings``);
- update GFLOP/s: the update's floating-point work (forward and backward GEMMs of both networks over the
  update's minibatches, plus kl_after's forward over the rollout; counted from the layer sizes) over the
  update phase's time;
- MiB/seed: (peak resident memory of the process - its resident memory after the imports) / n.

Every learner runs in a fresh process (``--worker``), seeds 0..n-1, from a fresh start: the first
iterations of training are measured, so episodes are short (later in training evaluation episodes get
longer). The preset's ``total_steps`` is kept, so the entropy-coefficient schedule is the preset's.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import load_line, load_warning  # noqa: E402

PHASES: tuple[str, ...] = ("acting", "gae", "update", "eval")


@dataclass(frozen=True)
class Case:
    """One environment of the benchmark, on its paper preset."""

    name: str
    """Short name for ``--cases``."""
    env_id: str
    """Gymnasium id."""
    steps: int
    """Default env steps per member (whole rollouts; ``--steps`` overrides it)."""


CASES: tuple[Case, ...] = (
    Case("cartpole", "CartPole-v1", 28_000),
    Case("acrobot", "Acrobot-v1", 14_000),
    Case("lunarlander", "LunarLander-v3", 14_000),
    Case("halfcheetah", "HalfCheetah-v5", 10_240),
    Case("hopper", "Hopper-v5", 10_240),
)


def raw_sps(env_id: str, seconds: float, seed: int = 0) -> float:
    """Random-action environment steps per second of one ``gym.make`` environment, resets included,
    stepped in chunks of 1000 until at least ``seconds`` have passed."""
    env = gym.make(env_id)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    sample, step, reset = env.action_space.sample, env.step, env.reset
    steps, start = 0, time.perf_counter()
    while steps == 0 or time.perf_counter() - start < seconds:
        for _ in range(1000):
            _, _, terminated, truncated, _ = step(sample())
            if terminated or truncated:
                reset()
        steps += 1000
    elapsed = time.perf_counter() - start
    env.close()
    return steps / elapsed


def layer_sps(env_id: str, size: int, seconds: float, seed: int = 0) -> float:
    """Random-action env steps per second summed over ``size`` members of the seed-batched learner's
    environment layer (``lockstep.member_envs`` with lockstep allowed, as the learner builds it), seeded
    resets included, stepped until at least ``seconds`` have passed."""
    import numpy as np

    from trainables.ppo.lockstep import GymEnvs, member_envs

    envs = [gym.make(env_id) for _ in range(size)]
    layer = member_envs(envs, lockstep=True)
    space = envs[0].action_space
    discrete = isinstance(space, gym.spaces.Discrete)
    as_list = discrete and isinstance(layer, GymEnvs)  # GymEnvs takes Python ints for a discrete env
    rng = np.random.default_rng(seed)
    out = np.zeros((size, envs[0].observation_space.shape[0]))
    for i in range(size):
        layer.reset(i, int(rng.integers(2**31 - 1)))
    steps, start = 0, time.perf_counter()
    while steps == 0 or time.perf_counter() - start < seconds:
        for _ in range(200):
            if discrete:
                actions: Any = rng.integers(space.n, size=size)
                actions = actions.tolist() if as_list else actions
            else:
                actions = rng.uniform(space.low, space.high, (size, space.shape[0]))
            _, terminated, truncated = layer.step(actions, out)
            for i in np.flatnonzero(terminated | truncated).tolist():
                layer.reset(i, int(rng.integers(2**31 - 1)))
        steps += 200 * size
    elapsed = time.perf_counter() - start
    layer.close()
    return steps / elapsed


def mlp_flops(sizes: list[int]) -> tuple[int, int]:
    """(forward, forward + backward) floating-point operations per row of an MLP with these widths: 2
    per multiply-add; the backward pass computes every weight gradient and every input gradient but the
    first layer's."""
    products = [a * b for a, b in zip(sizes[:-1], sizes[1:])]
    forward = 2 * sum(products)
    return forward, forward + 2 * sum(products) + 2 * sum(products[1:])


def update_flops(config: Any, obs_dim: int, n_out: int, continuous: bool) -> float:
    """Floating-point work of one member's update phase: every minibatch's actor and critic forward and
    backward passes, plus kl_after's actor forward over the rollout (Methods 1/2 not counted exactly)."""
    from trainables.ppo.config import kept_count
    from trainables.ppo.networks import discrete_hidden

    d = config.d_model
    hidden = [d, d, d] if continuous else discrete_hidden(d)
    critic_hidden = [d, d] if continuous else discrete_hidden(d)
    actor_f, actor_fb = mlp_flops([obs_dim, *hidden, n_out])
    _, critic_fb = mlp_flops([obs_dim, *critic_hidden, 1])
    n = config.rollout_steps
    kept = kept_count(config.subsample_fraction, n) if config.method == "subsample" else n
    return config.update_epochs * kept * (actor_fb + critic_fb) + n * actor_f


def _rss_mib(field: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def worker(job: dict[str, Any]) -> dict[str, Any]:
    """One learner in this process: training until ``budget`` env steps per member, with a short raw-rate
    sample before the first and after every training iteration (not timed as training); rates and memory.
    The raw rate is the mean of the samples, taken interleaved with the training run, because this
    machine's speed drifts by 10-20% within minutes when other work shares its cores."""
    import torch
    from threadpoolctl import threadpool_limits

    from trainables.ppo.batched import SeedBatchTrainer
    from trainables.ppo.config import PPOConfig
    from trainables.ppo.presets import paper_preset
    from trainables.ppo.trainer import PPOTrainer

    torch.set_num_threads(1)
    threadpool_limits(1, user_api="blas")
    params = paper_preset(job["env_id"], job["p"])
    params["total_steps"] = max(params["total_steps"], job["budget"])
    config = PPOConfig(**params)
    base_rss = _rss_mib("VmRSS")
    size = job["size"]
    if job["learner"] == "torch":
        trainer: Any = PPOTrainer(config)
        obs_dim, continuous = trainer.obs_dim, trainer.continuous
    else:
        trainer = SeedBatchTrainer.from_seeds(config, list(range(size)))
        obs_dim, continuous = trainer.obs_dim, trainer.continuous
    n_out = trainer.act_dim
    raws = [raw_sps(job["env_id"], job["raw_seconds"])]
    phases = dict.fromkeys(PHASES, 0.0)
    seconds = 0.0
    while trainer.env_steps < job["budget"]:
        start = time.perf_counter()
        trainer.train_iteration()
        seconds += time.perf_counter() - start
        for name in PHASES:
            phases[name] += trainer.last_timings[name]
        raws.append(raw_sps(job["env_id"], job["raw_seconds"]))
    steps = trainer.env_steps * size
    trainer.close()
    peak_rss = _rss_mib("VmHWM")  # the learner's peak, before the env layer's own measurement
    layer = layer_sps(job["env_id"], size, job["raw_seconds"] * 3) if job["learner"] == "batched" else None
    return {"steps": steps, "seconds": seconds, "phases": phases, "raw": sum(raws) / len(raws), "layer": layer,
            "raw_spread": (max(raws) - min(raws)) / (sum(raws) / len(raws)),
            "flops": update_flops(config, obs_dim, n_out, continuous) * steps / config.rollout_steps,
            "peak_rss": peak_rss, "base_rss": base_rss}


def run_worker(job: dict[str, Any]) -> dict[str, Any]:
    proc = subprocess.run([sys.executable, __file__, "--worker", json.dumps(job)], capture_output=True,
                          text=True, check=False, cwd=ROOT)
    if proc.returncode != 0:
        raise RuntimeError(f"worker {job} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cases", nargs="+", choices=[c.name for c in CASES], default=[c.name for c in CASES],
                        help="which environments (default: all five)")
    parser.add_argument("--sizes", nargs="+", type=int, default=[1, 2, 5, 10],
                        help="batch sizes S of the seed-batched learner (default 1 2 5 10)")
    parser.add_argument("--steps", type=int, default=None,
                        help="env steps per member, rounded up to whole rollouts (default: " +
                             ", ".join(f"{c.name} {c.steps}" for c in CASES) + ")")
    parser.add_argument("--p", type=float, nargs="+", default=[1.0],
                        help="subsample fractions p, each run as its own rows (default 1: vanilla)")
    parser.add_argument("--raw-seconds", type=float, default=0.3,
                        help="seconds of each raw-rate sample, taken before the first and after every "
                             "training iteration (default 0.3)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs per learner and S; the one with the median ratio is shown (default 1)")
    parser.add_argument("--no-torch", action="store_true", help="skip the torch PPOTrainer baseline")
    parser.add_argument("--json", type=Path, help="also write every measurement here")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(worker(json.loads(args.worker))))
        return 0
    warning = load_warning()
    if warning:
        print(warning)
    print(f"at start: {load_line()}; one torch thread, one BLAS thread, {os.cpu_count()} CPUs")

    results: list[dict[str, Any]] = []
    for case, p in ((c, p) for c in CASES if c.name in args.cases for p in args.p):
        jobs = [] if args.no_torch else [("torch", 1)]
        jobs += [("batched", s) for s in args.sizes]
        for learner, size in jobs:
            job = {"env_id": case.env_id, "p": p, "budget": args.steps or case.steps, "learner": learner,
                   "size": size, "raw_seconds": args.raw_seconds}
            runs = [run_worker(job) for _ in range(args.repeats)]
            # the repeat with the median ratio to the raw rate
            runs.sort(key=lambda r: r["steps"] / r["seconds"] / r["raw"])
            r = runs[len(runs) // 2] | job
            results.append(r)
            print(f"  {case.env_id} p={p:g} {learner} S={size}: {r['steps']} steps in {r['seconds']:.1f}s, raw "
                  f"{r['raw']:.0f}/s (samples spread over {100 * r['raw_spread']:.0f}%)", flush=True)

    print()
    print("| env | raw steps/s | learner | S | steps/s (sum) | x raw | x torch | env layer x raw | acting | gae "
          "| update | eval | update GFLOP/s | MiB/seed |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        rate = r["steps"] / r["seconds"]
        torch_r = next((t for t in results if t["env_id"] == r["env_id"] and t["p"] == r["p"]
                        and t["learner"] == "torch"), None)
        vs_torch = f"{rate / (torch_r['steps'] / torch_r['seconds']):.2f}" if torch_r else "n/a"
        total = sum(r["phases"].values())
        split = " | ".join(f"{r['phases'][name] / total:.2f}" for name in PHASES)
        gflops = r["flops"] / r["phases"]["update"] / 1e9
        per_seed = (r["peak_rss"] - r["base_rss"]) / r["size"]
        name = r["env_id"] if r["p"] == 1.0 else f"{r['env_id']} p={r['p']:g}"
        layer = f"{r['layer'] / r['raw']:.2f}" if r["layer"] else "n/a"
        print(f"| {name} | {r['raw']:.0f} | {r['learner']} | {r['size']} | {rate:.0f} | {rate / r['raw']:.2f} "
              f"| {vs_torch} | {layer} | {split} | {gflops:.0f} | {per_seed:.1f} |")
    print("\nx raw: summed training env steps/s over one raw env's random-action steps/s; env layer x raw: the "
          "batched learner's env layer for S members, random actions, over the same raw rate; acting..eval: "
          "fractions of the iterations' time; MiB/seed: (peak RSS - RSS after imports) / S")
    print(f"at end: {load_line()}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
