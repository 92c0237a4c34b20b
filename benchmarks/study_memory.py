"""Peak memory and wall time of whole smoke studies, run by hand (not CI).

    python benchmarks/study_memory.py                                   # CartPole and Hopper smoke studies
    python benchmarks/study_memory.py search_spaces/lunarlander.py      # any study file

Each file runs as ``python -m study.run FILE --smoke`` (local two-core Ray, tiny budgets, both stages,
the threshold report at the end) in a fresh temporary folder with its own sqlite MLflow store. Twice a
second this script reads the memory of the study's whole process tree from /proc (Linux): the driver,
Ray's GCS, raylet, dashboard agents and workers. It prints the peak of the RSS sum, the peak of the PSS
sum (shared library pages counted once: the memory the study really holds), and the largest RSS a
single process reached, with its name.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.common import MemorySampler, load_line, load_warning  # noqa: E402

DEFAULT_FILES = ("search_spaces/cartpole.py", "search_spaces/hopper.py")


def run_smoke(path: Path) -> tuple[float, MemorySampler, int, str]:
    """Run one smoke study; (wall seconds, the memory sampler, exit code, the output's tail)."""
    env = {**os.environ, "RAY_AUTH_MODE": "disabled"}
    with tempfile.TemporaryDirectory(prefix="study-memory-") as tmp:
        command = [sys.executable, "-m", "study.run", str(path.resolve()), "--smoke",
                   "--tracking-uri", f"sqlite:///{tmp}/mlflow.db", "--storage-path", f"{tmp}/ray_results"]
        start = time.perf_counter()
        proc = subprocess.Popen(command, cwd=tmp, env={**env, "PYTHONPATH": str(ROOT)},
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        with MemorySampler(interval=0.5, root=proc.pid) as memory:
            out, _ = proc.communicate()
        return time.perf_counter() - start, memory, proc.returncode, out[-2000:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="*", type=Path, default=[Path(f) for f in DEFAULT_FILES],
                        help=f"study files (default: {' '.join(DEFAULT_FILES)})")
    args = parser.parse_args(argv)
    missing = [str(f) for f in args.files if not f.is_file()]
    if missing:
        print(f"error: no such study file: {', '.join(missing)}", file=sys.stderr)
        return 2
    warning = load_warning()
    if warning:
        print(warning)
    print(f"at start: {load_line()}")
    rows = ["| study (--smoke) | wall s | peak RSS sum MiB | peak PSS sum MiB | largest process peak RSS MiB |",
            "|---|---|---|---|---|"]
    for path in args.files:
        print(f"[{path}] smoke study ...", flush=True)
        wall, memory, code, tail = run_smoke(path)
        if code != 0:
            print(f"error: the smoke study of {path} exited with {code}:\n{tail}", file=sys.stderr)
            return 1
        rows.append(f"| {path} | {wall:.0f} | {memory.peak_rss:.0f} | {memory.peak_pss:.0f} | "
                    f"{memory.peak_process_rss:.0f} ({memory.peak_process_name}) |")
    print()
    print("\n".join(rows))
    print(f"at end: {load_line()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
