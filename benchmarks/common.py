"""Helpers shared by the benchmark scripts: the machine-load warning and memory readings (Linux)."""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

LOAD_LIMIT = 0.5
"""A 1-minute load average above this means other work shares the CPUs and the figures are low."""


def load_warning(limit: float = LOAD_LIMIT, note: str = "") -> str | None:
    """A warning line when the 1-minute load average is above ``limit`` (with ``note`` appended)."""
    load = os.getloadavg()[0]
    if load > limit:
        return (f"warning: the 1-minute load average is {load:.2f} (> {limit}): other processes share the "
                f"CPUs, so these figures understate an idle machine{note}")
    return None


def load_line() -> str:
    """The load averages (1, 5, 15 minutes) as one line."""
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg())


def _cpu_busy_idle() -> tuple[int, int]:
    """(busy, idle) clock ticks of all CPUs since boot, from /proc/stat (Linux)."""
    fields = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + fields[4]  # idle + iowait
    return sum(fields) - idle, idle


def wait_until_quiet(busy_cpus: float = 0.1, window: float = 0.5, timeout: float = 20.0) -> float:
    """Wait until the machine runs less than ``busy_cpus`` CPUs' worth of work over ``window`` seconds.

    After a Tune run, Ray tears down the trial's worker process and starts idle ones in its place, which
    takes a CPU for a second or two; a run measured meanwhile shares the machine with it. Returns the
    seconds waited (``timeout`` at most); on a machine without /proc/stat it returns at once.
    """
    start = time.monotonic()
    try:
        before = _cpu_busy_idle()
    except OSError:
        return 0.0
    cpus = os.cpu_count() or 1
    while time.monotonic() - start < timeout:
        time.sleep(window)
        after = _cpu_busy_idle()
        busy, idle = after[0] - before[0], after[1] - before[1]
        before = after
        if busy + idle and cpus * busy / (busy + idle) < busy_cpus:
            break
    return time.monotonic() - start


def peak_rss_mib() -> float:
    """Peak resident memory of this process so far, MiB.

    Linux: ``VmHWM`` of /proc/self/status, the high-water mark of this program's own memory. Not
    ``getrusage``'s ``ru_maxrss`` there: it carries over the RSS of the process before ``exec``, so a
    child started by a large parent (``subprocess`` forks, then execs) reports at least the parent's size.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux, bytes on macOS


def _children_map() -> dict[int, list[int]]:
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        # Field 4 is the parent pid; the command name (field 2) may contain spaces, so split after ')'.
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        children.setdefault(ppid, []).append(int(entry.name))
    return children


def process_tree(root: int | None = None) -> list[int]:
    """``root`` (default: this process) and all its descendants, read from /proc."""
    root = os.getpid() if root is None else root
    children = _children_map()
    tree, todo = [], [root]
    while todo:
        pid = todo.pop()
        tree.append(pid)
        todo.extend(children.get(pid, []))
    return tree


def process_memory_mib(pid: int) -> tuple[str, float, float] | None:
    """(command name, RSS, PSS) of one process in MiB, or None when it is gone or not ours to read."""
    try:
        name = Path(f"/proc/{pid}/comm").read_text().strip()
        rss = pss = 0.0
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Rss:"):
                rss = int(line.split()[1]) / 1024.0
            elif line.startswith("Pss:"):
                pss = int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return name, rss, pss


class MemorySampler:
    """Samples the memory of a process tree (default: this process's) in a background thread.

    Keeps the peaks of the RSS and PSS sums over the tree and the largest RSS of a single process. RSS
    counts shared pages (the torch and Ray libraries) once per process; PSS splits them between the
    processes that share them, so its sum is the memory the whole run holds.
    """

    def __init__(self, interval: float = 1.0, root: int | None = None) -> None:
        self.interval, self.root = interval, root
        self.peak_rss = self.peak_pss = self.peak_process_rss = 0.0
        self.peak_process_name = ""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            readings = [m for m in map(process_memory_mib, process_tree(self.root)) if m is not None]
            self.peak_rss = max(self.peak_rss, sum(m[1] for m in readings))
            self.peak_pss = max(self.peak_pss, sum(m[2] for m in readings))
            for name, rss, _ in readings:
                if rss > self.peak_process_rss:
                    self.peak_process_rss, self.peak_process_name = rss, name
            self._stop.wait(self.interval)

    def __enter__(self) -> MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._stop.set()
        self._thread.join()


def run_core(configs: list[dict[str, Any]]) -> dict[str, float]:
    """Train the learner a trial uses (``make_learner``) on full PPOConfig dicts (one per seed), one
    thread; summed env steps, seconds and peak RSS."""
    import torch
    from threadpoolctl import threadpool_limits

    from trainables.ppo.config import PPOConfig
    from trainables.ppo.learner import make_learner

    torch.set_num_threads(1)
    threadpool_limits(limits=1, user_api="blas")
    learner = make_learner([PPOConfig(**c) for c in configs])
    start = time.perf_counter()
    while not learner.done:
        learner.train_iteration()
    elapsed = time.perf_counter() - start
    steps = learner.env_steps * len(configs)
    learner.close()
    return {"steps": float(steps), "seconds": elapsed, "peak_rss_mib": peak_rss_mib()}


def core_in_subprocess(configs: list[dict[str, Any]]) -> dict[str, float]:
    """:func:`run_core` in a fresh Python process (only the core imported: no Ray, no MLflow)."""
    proc = subprocess.run([sys.executable, __file__, "core", json.dumps(configs)], capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"the standalone core failed:\n{proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    # ``python benchmarks/common.py core CONFIGS_JSON``: what core_in_subprocess runs.
    if len(sys.argv) != 3 or sys.argv[1] != "core":
        sys.exit("usage: python benchmarks/common.py core CONFIGS_JSON")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    print(json.dumps(run_core(json.loads(sys.argv[2]))))
