"""A fork server for the suite's ``python -m study.run`` runs: one Python per test worker that has imported
the libraries a study's driver uses once (Ray, Ray Tune, MLflow, Optuna, scipy, matplotlib, pandas,
pyarrow, gymnasium: 2.5-3 CPU-s per process on the 2-core machine) and forks a fresh process for each run.

The forked child is the command a user types, less the interpreter's start: its own pid, working folder,
environment, stdin from /dev/null, stdout and stderr to files, ``sys.argv`` as ``-m`` sets it, and
``study.run`` run as ``__main__`` by runpy; it ends the way that command ends (SystemExit's code, an
uncaught exception's traceback and exit status 1, atexit handlers and Ray's shutdown run). Nothing of the
study is imported here before the fork, only third-party libraries, so every run executes the project's
code afresh. Runs that a test signals or kills mid-way (tests/test_study_interrupts.py, the lifecycle and
recovery kills) stay real subprocesses: a test holds their Popen.

Protocol, one JSON line each way on stdin / stdout: the request {"argv", "cwd", "env", "stdout",
"stderr"}; the replies {"pid"} at the fork and {"rc"} when the child ended (negative: killed by that
signal, as subprocess reports it). End of stdin ends the server.
"""

from __future__ import annotations

import json
import os
import runpy
import sys
import tempfile
import threading

PRELOAD = ("ray", "ray.tune", "mlflow", "optuna", "scipy.stats", "matplotlib.pyplot", "pandas", "pyarrow.parquet",
           "gymnasium")
"""What a study's driver imports anyway. Not torch: the driver never imports it (its trial workers do; only
--dry-run's rate measurement loads it), and a child here should pay for it where the real command would."""


_BASE_PATH: list[str] = []
"""sys.path less the script's folder and PYTHONPATH's (what the interpreter adds for any command)."""


def _preload() -> None:
    ours = {p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p}
    _BASE_PATH[:] = [p for p in sys.path[1:] if p not in ours]
    import importlib

    for name in PRELOAD:
        importlib.import_module(name)
    # A fork copies only the calling thread. The native threads these imports start (OpenBLAS's pools of
    # numpy and scipy, pyarrow's jemalloc) have fork handlers (OpenBLAS shuts its pool down before a fork
    # and restarts it on use, as in any multiprocessing "fork" child); a Python thread would have none.
    if threading.active_count() != 1:
        raise SystemExit(f"study_forkserver: {threading.enumerate()} after the imports; a fork is not safe")


def _child(request: dict) -> None:
    """In the forked process: become ``python -m study.run ARGV`` and run it (never returns)."""
    os.chdir(request["cwd"])
    os.environ.clear()
    os.environ.update(request["env"])
    devnull = os.open(os.devnull, os.O_RDONLY)
    out = os.open(request["stdout"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    err = os.open(request["stderr"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    for fd, target in ((devnull, 0), (out, 1), (err, 2)):
        os.dup2(fd, target)
        os.close(fd)
    sys.stdin = open(0, closefd=False)
    sys.stdout = open(1, "w", closefd=False)  # block-buffered, as Python makes a file or pipe
    sys.stderr = open(2, "w", closefd=False, buffering=1, errors="backslashreplace")
    sys.argv = ["-m", *request["argv"]]
    # sys.path as `python -m` builds it: the working folder, then PYTHONPATH's folders, then the rest.
    extra = [p for p in request["env"].get("PYTHONPATH", "").split(os.pathsep) if p]
    sys.path[:] = [request["cwd"], *extra, *_BASE_PATH]
    tempfile.tempdir = None  # gettempdir() caches its answer; this environment's TMPDIR decides again
    # An uncaught exception or SystemExit leaves through the interpreter's own exit, as in the real
    # command: traceback, exit code, atexit handlers.
    runpy.run_module("study.run", run_name="__main__", alter_sys=True)
    raise SystemExit(0)


def serve() -> None:
    _preload()
    replies = sys.stdout
    for line in sys.stdin:
        request = json.loads(line)
        replies.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            _child(request)
        replies.write(json.dumps({"pid": pid}) + "\n")
        replies.flush()
        _, status = os.waitpid(pid, 0)
        replies.write(json.dumps({"rc": os.waitstatus_to_exitcode(status)}) + "\n")
        replies.flush()


if __name__ == "__main__":
    serve()
