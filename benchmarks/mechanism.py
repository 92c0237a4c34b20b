"""What the paper's measurements see at each p, and what dropping transitions does beyond taking fewer
optimizer steps: run by hand (not CI).

    python benchmarks/mechanism.py                                     # CartPole 100k, Hopper 150k, 3 seeds
    python benchmarks/mechanism.py --envs CartPole-v1 --seeds 0 --steps 14000   # a quick look

Every run uses the paper preset at its p, with ``gradient_diagnostics`` on: p = 1 is vanilla PPO; at
p < 1 both ``subsample`` (Method 3) and the ``steps_matched`` control (every transition, Method 3's
number of optimizer steps) run with the same seeds. Per (env, p, method), over seeds (mean, and the per-
seed values where it matters):

- ``kl`` vs ``kl_after``: means over the run's updates of the in-update k1 estimator and of the post-update
  k3 KL over the whole rollout;
- ``entropy`` vs ``entropy_squashed``: means over updates of the Gaussian (pre-tanh) entropy and of the
  entropy of the acting, tanh-squashed policy (discrete: equal);
- B_simple / T: the median over updates of ``grad_noise_scale`` divided by the rollout length T, and the
  medians of the two gradient cosines;
- final ``eval_return``: the last update's evaluation (5 seeded deterministic episodes).

``--fixed-state`` adds a controlled comparison: one vanilla run trained for ``--warmup-updates`` updates,
one rollout collected from it, then the same update from that same state and rollout repeated
``--repeats`` times (fresh minibatch and subsample draws) for vanilla and for ``subsample`` and
``steps_matched`` at each p < 1, all with the p = 1 column of the preset (so the networks and epochs are
the same and only what enters the update differs); it prints the mean and sd of ``kl`` and ``kl_after``.

Runs go to separate processes, ``--jobs`` at a time, one torch and one BLAS thread each; the JSON lines of
every run are kept in ``--out`` and a finished run is not run again (``--fresh`` reruns). On the shared
machine run it under ``flock -s /tmp/cpu.lock``.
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

BUDGETS = {"CartPole-v1": 100_800, "Hopper-v5": 153_600}
"""Default steps per run: 72 CartPole updates of 1400, 75 Hopper updates of 2048."""


def run_name(env_id: str, p: float, method: str, seed: int, steps: int) -> str:
    return f"{env_id}_p{p:g}_{method}_s{seed}_{steps}.jsonl"


def run_one(out: str, env_id: str, p: float, method: str, seed: int, steps: int) -> tuple[str, float]:
    """One paper-preset run with diagnostics on; writes its rows as JSON lines; returns (path, seconds)."""
    import torch

    from trainables.ppo.config import make_config
    from trainables.ppo.presets import paper_preset
    from trainables.ppo.trainer import PPOTrainer

    torch.set_num_threads(1)
    path = Path(out) / run_name(env_id, p, method, seed, steps)
    start = time.perf_counter()
    trainer = PPOTrainer(make_config(paper_preset(env_id, p, method) | {
        "seed": seed, "total_steps": steps, "gradient_diagnostics": True}))
    rows = []
    while not trainer.done:
        rows.append(trainer.train_iteration())
    trainer.close()
    tmp = path.with_suffix(".tmp")
    tmp.write_text("".join(json.dumps(row) + "\n" for row in rows))
    tmp.rename(path)
    return str(path), time.perf_counter() - start


def load(path: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summary_row(env_id: str, p: float, method: str, runs: list[list[dict[str, float]]], rollout: int) -> str:
    def per_seed(metric: str, how=np.mean) -> np.ndarray:
        return np.array([how([row[metric] for row in rows if metric in row]) for rows in runs])

    finals = np.array([rows[-1][M.EVAL_RETURN] for rows in runs])
    b_over_t = per_seed(M.GRAD_NOISE_SCALE, np.median) / rollout
    sd = finals.std(ddof=1) if len(finals) > 1 else 0.0
    return (f"| {env_id} | {p:g} | {method} | {len(runs)} | {per_seed(M.KL).mean():.5f} | "
            f"{per_seed(M.KL_AFTER).mean():.5f} | {per_seed(M.ENTROPY).mean():.3f} | "
            f"{per_seed(M.ENTROPY_SQUASHED).mean():.3f} | {b_over_t.mean():.3f} ({', '.join(f'{x:.3f}' for x in b_over_t)}) | "
            f"{per_seed(M.GRAD_COSINE_SUCCESSIVE, np.median).mean():.3f} | "
            f"{per_seed(M.GRAD_COSINE_BATCH, np.median).mean():.3f} | {finals.mean():.1f} ± {sd:.1f} "
            f"({', '.join(f'{x:.0f}' for x in finals)}) |")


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
        for method in (["vanilla"] if p == 1.0 else ["subsample", "steps_matched"]):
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
    parser.add_argument("--envs", nargs="+", default=list(BUDGETS))
    parser.add_argument("--ps", nargs="+", type=float, default=[1.0, 0.75, 0.5])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=None, help="steps per run (default: per env, "
                        + ", ".join(f"{k} {v}" for k, v in BUDGETS.items()) + ")")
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
    args.out.mkdir(parents=True, exist_ok=True)

    from trainables.ppo.presets import paper_preset

    jobs = []
    for env_id in args.envs:
        steps = args.steps or BUDGETS.get(env_id, 100_000)
        for p in args.ps:
            for method in (["vanilla"] if p == 1.0 else ["subsample", "steps_matched"]):
                for seed in args.seeds:
                    jobs.append((env_id, p, method, seed, steps))
    todo = [j for j in jobs if args.fresh or not (args.out / run_name(*j)).exists()]
    print(f"{len(jobs)} runs ({len(todo)} to run), {args.jobs} at a time, into {args.out}", flush=True)
    start = time.perf_counter()
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = [pool.submit(run_one, str(args.out), *job) for job in todo]
        for future in futures:
            path, seconds = future.result()
            print(f"  {Path(path).name}: {seconds:.0f}s", flush=True)
    print(f"all runs: {time.perf_counter() - start:.0f}s wall\n")

    print("| env | p | method | seeds | kl (k1, in update) | kl_after (k3, rollout) | entropy (Gaussian) "
          "| entropy_squashed | B_simple / T, median over updates (per seed) | cos successive | cos batch "
          "| final eval_return (per seed) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for env_id in args.envs:
        steps = args.steps or BUDGETS.get(env_id, 100_000)
        rollout = paper_preset(env_id)["rollout_steps"]
        for p in args.ps:
            for method in (["vanilla"] if p == 1.0 else ["subsample", "steps_matched"]):
                runs = [load(args.out / run_name(env_id, p, method, s, steps)) for s in args.seeds]
                print(summary_row(env_id, p, method, runs, rollout))
    return 0


if __name__ == "__main__":
    sys.exit(main())
