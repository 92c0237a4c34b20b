"""The paper's mechanism, measured, and what each control arm does with the data: run by hand (not CI).

    python benchmarks/mechanism.py                                     # five envs, 3 seeds, ~100k steps each
    python benchmarks/mechanism.py --envs CartPole-v1 --seeds 0 --steps 14000   # a quick look
    python benchmarks/mechanism.py --fixed-state                       # one update from one fixed state instead

Every run is the paper preset at its p with the seed-batched learner (the seeds of a cell train together,
as a study trial trains them): p = 1 is vanilla PPO, with ``gradient_diagnostics`` on; at every p < 1 the
three arms run with the same seeds, without diagnostics: ``subsample`` (Method 3), ``resampled`` (Method
3's minibatches drawn afresh from all T every epoch) and ``steps_matched`` (every transition, Method 3's
number of steps per epoch, larger minibatches). Printed:

1. the mechanism at p = 1, per environment, over all updates of all seeds: the mean cosine between
   per-transition policy gradients at lags 1 and 16 and between random pairs (``grad_cosine_lag*``,
   ``grad_cosine_random_pairs``), B_simple from random minibatches and from contiguous time blocks of the
   same size (each pooled as a ratio of means over updates, ``diagnostics.pooled_noise_scale``: an update
   whose |G|^2 estimate is <= 0 counts), the design effect (mean block trace / mean random trace) and
   T / design effect (how many independent transitions a rollout is worth); beside it, the final
   ``eval_return`` (mean over seeds of the last evaluation) of vanilla and of the three arms at each p;
2. the whole lag curve at p = 1 (k = 1, 2, 4, 8, 16, 64 and random pairs);
3. per (env, p, arm): ``kl`` against ``kl_after`` and ``entropy`` against ``entropy_squashed`` (means
   over updates and seeds), optimizer steps and transitions trained on per update.

``--fixed-state`` adds a controlled comparison: one vanilla run trained for ``--warmup-updates`` updates,
one rollout collected from it, then the same update from that same state and rollout repeated
``--repeats`` times (fresh minibatch and subsample draws) for vanilla and for every arm at each p < 1, all
with the p = 1 column of the preset (so the networks and epochs are the same and only what enters the
update differs); it prints the mean and sd of ``kl`` and ``kl_after``.

Runs go to separate processes, ``--jobs`` at a time, one BLAS thread each; the JSON lines of every run
(one object per update: the seeds' rows) are kept in ``--out`` and a finished run is not run again
(``--fresh`` reruns). On the shared machine run it under ``nice``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one trial = one CPU; set before numpy loads

import argparse  # noqa: E402
import json  # noqa: E402
import multiprocessing  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from trainables.ppo import metrics as M  # noqa: E402
from trainables.ppo.diagnostics import pooled_noise_scale  # noqa: E402

ENVS: tuple[str, ...] = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "HalfCheetah-v5", "Hopper-v5")
STEPS: dict[str, int] = {"CartPole-v1": 100_800, "Acrobot-v1": 100_800, "LunarLander-v3": 100_800,
                         "HalfCheetah-v5": 102_400, "Hopper-v5": 102_400}
"""Default steps per seed: 72 updates of 1400 (discrete), 50 of 2048 (MuJoCo); short of the paper's
budgets (0.5-1.2M), so the returns are early-training ones."""
ARMS: tuple[str, ...] = ("subsample", "resampled", "steps_matched")


def cells(ps: list[float]) -> list[tuple[float, str]]:
    return [(p, m) for p in ps for m in (["vanilla"] if p == 1.0 else list(ARMS))]


def run_name(env_id: str, p: float, method: str, seeds: list[int], steps: int) -> str:
    return f"{env_id}_p{p:g}_{method}_s{'-'.join(map(str, seeds))}_{steps}.jsonl"


def run_one(out: str, env_id: str, p: float, method: str, seeds: list[int], steps: int) -> tuple[str, float]:
    """One paper-preset cell, its seeds batched, diagnostics on at p = 1; writes one JSON line per update
    (the list of the seeds' rows); returns (path, seconds)."""
    from trainables.ppo.batched import SeedBatchTrainer
    from trainables.ppo.config import make_config
    from trainables.ppo.presets import paper_preset

    path = Path(out) / run_name(env_id, p, method, seeds, steps)
    start = time.perf_counter()
    config = make_config(paper_preset(env_id, p, method) | {"total_steps": steps, "gradient_diagnostics": p == 1.0})
    trainer = SeedBatchTrainer.from_seeds(config, seeds)
    lines = []
    while not trainer.done:
        lines.append(json.dumps(trainer.train_iteration()) + "\n")
    trainer.close()
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(lines))
    tmp.rename(path)
    return str(path), time.perf_counter() - start


def load(path: Path) -> list[list[dict[str, float]]]:
    """Per seed, its rows (a diverged seed's stop at its last update)."""
    updates = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [[u[i] for u in updates if u[i] is not None] for i in range(len(updates[0]))]


def values(runs: list[list[dict[str, float]]], metric: str) -> np.ndarray:
    return np.array([row[metric] for rows in runs for row in rows if metric in row])


def final_return(runs: list[list[dict[str, float]]]) -> str:
    finals = np.array([[r[M.EVAL_RETURN] for r in rows if M.EVAL_RETURN in r][-1] for rows in runs])
    sd = finals.std(ddof=1) if len(finals) > 1 else 0.0
    return f"{finals.mean():.0f} ± {sd:.0f}"


def mechanism(runs: list[list[dict[str, float]]], rollout: int) -> dict[str, float]:
    """The p = 1 mechanism figures over all updates of all seeds."""
    out = {name: float(values(runs, name).mean()) for name in (*M.GRAD_COSINE_LAGS, M.GRAD_COSINE_RANDOM_PAIRS)}
    out["b_random"] = pooled_noise_scale(values(runs, M.GRAD_NOISE_TRACE), values(runs, M.GRAD_NOISE_SIGNAL))
    out["b_blocks"] = pooled_noise_scale(values(runs, M.GRAD_NOISE_TRACE_BLOCKS),
                                         values(runs, M.GRAD_NOISE_SIGNAL_BLOCKS))
    out["undefined_random"] = float(np.mean(values(runs, M.GRAD_NOISE_SIGNAL) <= 0))
    out["undefined_blocks"] = float(np.mean(values(runs, M.GRAD_NOISE_SIGNAL_BLOCKS) <= 0))
    out["deff"] = float(values(runs, M.GRAD_NOISE_TRACE_BLOCKS).mean() / values(runs, M.GRAD_NOISE_TRACE).mean())
    out["effective"] = rollout / out["deff"]
    return out


def fixed_state(env_id: str, ps: list[float], warmup: int, repeats: int, seed: int) -> list[str]:
    """kl and kl_after of one update from one fixed state and rollout, per method and p (table lines)."""
    import torch

    from trainables.ppo.config import make_config
    from trainables.ppo.presets import paper_preset
    from trainables.ppo.trainer import PPOTrainer

    torch.set_num_threads(1)
    base = paper_preset(env_id) | {"seed": seed}
    trainer = PPOTrainer(make_config(base))
    for _ in range(warmup):
        trainer.train_iteration()
    rollout, _ = trainer.collect_rollout()
    batch, _ = trainer.prepare_batch(rollout)
    saved = {name: getattr(trainer, name).state_dict() for name in ("actor", "critic", "actor_opt", "critic_opt")}
    env_steps = trainer.env_steps
    trainer.close()
    lines = []
    for p in ps:
        for method in (["vanilla"] if p == 1.0 else list(ARMS)):
            probe = PPOTrainer(make_config(base | {"method": method, "subsample_fraction": p}))
            probe.env_steps = env_steps  # the same entropy coefficient
            kl, kl_after, steps = [], [], 0
            for _ in range(repeats):
                for name, state in saved.items():
                    getattr(probe, name).load_state_dict(state)
                result = probe.update(batch, probe.update_indices(len(rollout.rewards)))
                kl.append(result.metrics[M.KL])
                kl_after.append(result.metrics[M.KL_AFTER])
                steps = len(result.steps)
            probe.close()
            lines.append(f"| {env_id} | {p:g} | {method} | {steps} | {np.mean(kl):.5f} ± {np.std(kl):.5f} | "
                         f"{np.mean(kl_after):.5f} ± {np.std(kl_after):.5f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--ps", nargs="+", type=float, default=[1.0, 0.75, 0.5])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", nargs="+", default=[], metavar="N|ENV=N",
                        help="steps per seed: N for every env, ENV=N for one (default: per env, "
                        + ", ".join(f"{k} {v}" for k, v in STEPS.items()) + ")")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "mechanism")
    parser.add_argument("--fresh", action="store_true", help="rerun runs whose output exists")
    parser.add_argument("--fixed-state", action="store_true",
                        help="only the fixed-state comparison of kl and kl_after (no training runs)")
    parser.add_argument("--warmup-updates", type=int, default=10, help="fixed state: vanilla updates first")
    parser.add_argument("--repeats", type=int, default=20, help="fixed state: updates per method and p")
    args = parser.parse_args(argv)
    if args.fixed_state:
        print("| env | p | method | optimizer steps | kl (k1, in update), mean ± sd | kl_after (k3), mean ± sd |")
        print("|---|---|---|---|---|---|")
        for env_id in args.envs:
            for line in fixed_state(env_id, args.ps, args.warmup_updates, args.repeats, args.seeds[0]):
                print(line, flush=True)
        return 0
    if 1.0 not in args.ps:
        parser.error(f"--ps {args.ps}: the mechanism table needs p = 1 (vanilla, with the diagnostics)")
    args.out.mkdir(parents=True, exist_ok=True)

    from trainables.ppo.presets import paper_preset

    steps_of = {env_id: STEPS.get(env_id, 100_000) for env_id in args.envs}
    for item in args.steps:
        env_id, _, value = item.rpartition("=")
        if not value.isdigit() or int(value) < 1 or (env_id and env_id not in steps_of):
            parser.error(f"--steps {item!r}: expected a positive integer N or ENV=N with ENV one of "
                         f"{', '.join(args.envs)}")
        for key in ([env_id] if env_id else args.envs):
            steps_of[key] = int(value)
    jobs = [(env_id, p, method, args.seeds, steps_of[env_id]) for env_id in args.envs for p, method in cells(args.ps)]
    todo = [j for j in jobs if args.fresh or not (args.out / run_name(*j)).exists()]
    print(f"{len(jobs)} runs of {len(args.seeds)} seeds ({len(todo)} to run), {args.jobs} at a time, into {args.out}",
          flush=True)
    start = time.perf_counter()
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_one, str(args.out), *job) for job in todo]
        for future in futures:
            path, seconds = future.result()
            print(f"  {Path(path).name}: {seconds:.0f}s", flush=True)
    print(f"all runs: {time.perf_counter() - start:.0f}s wall\n")

    runs = {(env_id, p, method): load(args.out / run_name(env_id, p, method, args.seeds, steps_of[env_id]))
            for env_id in args.envs for p, method in cells(args.ps)}
    low = [p for p in args.ps if p < 1.0]
    arm_heads = " | ".join(f"p={p:g} {arm}" for p in low for arm in ARMS)
    print(f"Mechanism at p = 1 ({len(args.seeds)} seeds, paper presets) and final eval_return (mean ± sd over seeds)\n")
    print("| env (steps per seed) | cos lag 1 | cos lag 16 | cos random | B_simple random | B_simple blocks | "
          f"design effect | T / deff | vanilla | {arm_heads} |")
    print("|---|---|---|---|---|---|---|---|---|" + "---|" * len(low) * len(ARMS))
    figures = {}
    for env_id in args.envs:
        rollout = paper_preset(env_id)["rollout_steps"]
        f = figures[env_id] = mechanism(runs[(env_id, 1.0, "vanilla")], rollout)
        returns = " | ".join(final_return(runs[(env_id, p, arm)]) for p in low for arm in ARMS)
        print(f"| {env_id} ({steps_of[env_id] // 1000}k) | {f['grad_cosine_lag1']:.3f} | {f['grad_cosine_lag16']:.3f} | "
              f"{f[M.GRAD_COSINE_RANDOM_PAIRS]:.3f} | {f['b_random']:.0f} | {f['b_blocks']:.0f} | {f['deff']:.2f} | "
              f"{f['effective']:.0f} of {rollout} | {final_return(runs[(env_id, 1.0, 'vanilla')])} | {returns} |")
    print("\nB_simple: ratio of means over updates (an update whose |G|^2 estimate is <= 0 counts); "
          "updates with such an estimate, random / blocks: "
          + ", ".join(f"{e} {figures[e]['undefined_random']:.0%} / {figures[e]['undefined_blocks']:.0%}" for e in args.envs))
    print("\nLag curve at p = 1: mean cosine of per-transition policy gradients k steps apart\n")
    print("| env | " + " | ".join(f"k={k}" for k in M.TRANSITION_LAGS) + " | random pairs |")
    print("|---|" + "---|" * (len(M.TRANSITION_LAGS) + 1))
    for env_id in args.envs:
        f = figures[env_id]
        print(f"| {env_id} | " + " | ".join(f"{f[name]:.3f}" for name in M.GRAD_COSINE_LAGS)
              + f" | {f[M.GRAD_COSINE_RANDOM_PAIRS]:.3f} |")
    print("\nPer arm: means over updates and seeds\n")
    print("| env | p | method | steps / update | trained on / update | kl (k1) | kl_after (k3) | entropy | "
          "entropy_squashed |")
    print("|---|---|---|---|---|---|---|---|---|")
    for env_id in args.envs:
        preset_steps = {}
        for p, method in cells(args.ps):
            from trainables.ppo.config import make_config

            config = make_config(paper_preset(env_id, p, method))
            preset_steps[(p, method)] = config.minibatches_per_epoch * config.update_epochs
            r = runs[(env_id, p, method)]
            print(f"| {env_id} | {p:g} | {method} | {preset_steps[(p, method)]} | "
                  f"{values(r, M.KEPT_TRANSITIONS).mean():.0f} | {values(r, M.KL).mean():.5f} | "
                  f"{values(r, M.KL_AFTER).mean():.5f} | {values(r, M.ENTROPY).mean():.3f} | "
                  f"{values(r, M.ENTROPY_SQUASHED).mean():.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
