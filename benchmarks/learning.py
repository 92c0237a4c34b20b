"""Learning benchmark: the standalone core on the paper's presets, several seeds, run by hand (not CI).

    python benchmarks/learning.py --envs CartPole-v1 Acrobot-v1 --ps 1.0 0.75 --seeds 0 1 2 --jobs 2

Each run is ``python -m trainables.ppo ENV --subsample-fraction P --seed S --metrics-out FILE``; finished
runs are kept and skipped on a rerun. The summary prints, per environment and p, the mean over seeds of
eval_return at the final evaluation, and the best value of that seed-mean curve with the step where it
was first reached ("within N steps").
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"CartPole-v1": 475.0, "Acrobot-v1": -100.0, "LunarLander-v3": 200.0,
           "Hopper-v5": 2000.0, "HalfCheetah-v5": 1500.0}


def run_file(out: Path, env: str, p: float, seed: int, preset: str) -> Path:
    return out / f"{env}_{preset}_p{p:g}_s{seed}.jsonl"


def run_one(out: Path, env: str, p: float, seed: int, preset: str) -> tuple[Path, float]:
    path = run_file(out, env, p, seed, preset)
    done_marker = path.with_suffix(".done")
    if done_marker.exists():
        return path, 0.0
    start = time.perf_counter()
    cmd = [sys.executable, "-m", "trainables.ppo", env, "--subsample-fraction", str(p), "--seed",
           str(seed), "--preset", preset, "--metrics-out", str(path), "--quiet"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    done_marker.write_text(proc.stdout)
    elapsed = time.perf_counter() - start
    print(f"  finished {path.name} in {elapsed:.0f}s: {proc.stdout.strip().splitlines()[-1]}", flush=True)
    return path, elapsed


def eval_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(env_steps, eval_return) at the updates where eval_return changed or was refreshed."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    steps = np.array([r["env_steps"] for r in rows])
    evals = np.array([r.get("eval_return", math.nan) for r in rows])  # absent: no evaluation in that update
    return steps, evals


def summarize(out: Path, envs: list[str], ps: list[float], seeds: list[int], preset: str) -> str:
    lines = ["| env | preset | p | seeds | final eval_return (mean ± sd) | best of seed-mean curve | "
             "first reached at | target |", "|---|---|---|---|---|---|---|---|"]
    for env in envs:
        for p in ps:
            curves = [eval_curve(run_file(out, env, p, s, preset)) for s in seeds
                      if run_file(out, env, p, s, preset).with_suffix(".done").exists()]
            if not curves:
                continue
            n = min(len(c[0]) for c in curves)
            steps = curves[0][0][:n]
            evals = np.stack([c[1][:n] for c in curves])
            mean_curve = evals.mean(axis=0)
            finals = evals[:, -1]
            best = int(np.nanargmax(mean_curve))
            lines.append(f"| {env} | {preset} | {p:g} | {len(curves)} | {finals.mean():.1f} ± "
                         f"{finals.std():.1f} | {mean_curve[best]:.1f} | {int(steps[best])} | "
                         f"{TARGETS.get(env, float('nan')):g} |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=list(TARGETS))
    parser.add_argument("--ps", nargs="+", type=float, default=[1.0, 0.75])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "learning")
    parser.add_argument("--summary-only", action="store_true")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.summary_only:
        jobs = [(env, p, s) for env in args.envs for p in args.ps for s in args.seeds]
        print(f"{len(jobs)} runs, {args.jobs} at a time, into {args.out}", flush=True)
        with ThreadPoolExecutor(args.jobs) as pool:
            for future in [pool.submit(run_one, args.out, e, p, s, args.preset) for e, p, s in jobs]:
                future.result()
    print(summarize(args.out, args.envs, args.ps, args.seeds, args.preset))
    return 0


if __name__ == "__main__":
    sys.exit(main())
