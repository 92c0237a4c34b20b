"""Measure the random-policy return of the studied environments: the values of study.margins.ENV_FACTS.

    .venv/bin/python benchmarks/random_returns.py                      # the five studied envs, 100 episodes each
    .venv/bin/python benchmarks/random_returns.py --envs CartPole-v1 --episodes 20

Per environment: uniformly random actions (``action_space.sample()``, the space seeded with --seed),
episode i reset with seed --seed + i, ``gymnasium.make`` with its registered time limit; prints the mean
return, its SD across episodes, its standard error, the mean episode length, and whether the table in
study/margins.py holds the same mean (to the table's two decimals). Not a timing measurement.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from analysis.margins import ENV_FACTS, RANDOM_EPISODES, RANDOM_SEED, measure_random_return  # noqa: E402

ENVS = ("CartPole-v1", "Acrobot-v1", "LunarLander-v3", "HalfCheetah-v5", "Hopper-v5")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(ENVS))
    parser.add_argument("--episodes", type=int, default=RANDOM_EPISODES)
    parser.add_argument("--seed", type=int, default=RANDOM_SEED)
    args = parser.parse_args(argv)
    print(f"random policy: uniform actions, {args.episodes} episodes per env, reset seeds "
          f"{args.seed}..{args.seed + args.episodes - 1}")
    print(f"{'env':<16} {'mean':>10} {'sd':>9} {'se':>8} {'length':>8} {'dims':>5}  table")
    for env_id in args.envs:
        r = measure_random_return(env_id, args.episodes, args.seed)
        table = ENV_FACTS.get(env_id)
        if table is None:
            mark = "not in table"
        elif round(r.mean, 2) == table.random_return and r.action_dims == table.action_dims:
            mark = "same"
        else:
            mark = f"DIFFERS (table {table.random_return:g}, {table.action_dims} dims)"
        print(f"{env_id:<16} {r.mean:>10.2f} {r.sd:>9.2f} {r.sd / math.sqrt(r.episodes):>8.2f} "
              f"{r.mean_length:>8.1f} {r.action_dims:>5}  {mark}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
