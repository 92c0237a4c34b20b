"""Shared test set-up: single-threaded torch (small nets, deterministic and fast on 2 cores)."""

import os
import shutil
import tempfile

import pytest
import threadpoolctl
import torch

os.environ.setdefault("RAY_AUTH_MODE", "disabled")
# Every local Ray of the suite (in-process and in study subprocesses, which inherit it) starts without the
# three processes a one-machine study does not use (study/ray_setup.py, _lean_local_start): about 2 to 3
# CPU-seconds less per start, over the suite's dozens of starts.
os.environ.setdefault("STUDY_RAY_LEAN", "1")
torch.set_num_threads(1)
threadpoolctl.threadpool_limits(1, user_api="blas")  # numpy's BLAS single-threaded too: one trial = one CPU


# The files that take longest (each a real study or several), first: with `make test`'s `--dist loadfile`
# a worker takes whole files in collection order, so a long file collected last would run alone at the end
# while the other workers wait. Measured per file on the 2-core machine; the rest keep their order after.
LONGEST_FIRST = (  # per-file totals of a whole-suite run (a clean clone, 2026-12-24), longest first
    "test_study_reliability.py",
    "test_study_lifecycle.py",
    "test_study_cluster.py",
    "test_own_env.py",
    "test_study_waves.py",
    "test_results.py",
    "test_study_recover.py",
    "test_report.py",
    "test_study_resume.py",
    "test_study_interrupts.py",
    "test_study_smoke.py",
    "test_preflight.py",
    "test_search_spaces.py",
    "test_dose.py",
    "test_threshold_calibration.py",
)


def pytest_collection_modifyitems(session, config, items) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's own order is kept


# The suite's temporary folders (tmp_path: each test's MLflow sqlite store, Tune storage, study files) in
# memory where the machine has a tmpfs: sqlite commits every MLflow write with a flush to disk, about 14 ms
# each on the 2-core machine's disk against 0.1 ms on /dev/shm, and a tiny study writes thousands. Ray
# keeps its own temporary folder where it was (RAY_TMPDIR): its sockets' paths have a length limit, and
# its session logs need no memory. The folder goes when the run ends (STUDY_KEEP_TEST_TMP=1 keeps it).
RAM_TMP = "/dev/shm"
RAM_TMP_FREE = 2 << 30  # the suite writes about 300 MB
_ram_tmp: str | None = None


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config) -> None:
    global _ram_tmp
    if hasattr(config, "workerinput") or config.option.basetemp or os.environ.get("STUDY_TEST_TMP"):
        return  # an xdist worker (its folder comes from the controller), or a folder given by hand
    if not (os.path.isdir(RAM_TMP) and os.access(RAM_TMP, os.W_OK) and shutil.disk_usage(RAM_TMP).free > RAM_TMP_FREE):
        return
    os.environ.setdefault("RAY_TMPDIR", tempfile.gettempdir())
    _ram_tmp = tempfile.mkdtemp(prefix="study-tests-", dir=RAM_TMP)
    os.environ["STUDY_TEST_TMP"] = os.environ["TMPDIR"] = tempfile.tempdir = _ram_tmp  # workers inherit it


def pytest_unconfigure(config) -> None:
    if _ram_tmp and not os.environ.get("STUDY_KEEP_TEST_TMP"):
        shutil.rmtree(_ram_tmp, ignore_errors=True)
