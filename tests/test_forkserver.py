"""The suite's fork server (tests/study_forkserver.py) runs ``python -m study.run`` as the real command does:
the same exit status, stdout and stderr, the caller's working folder, environment and PYTHONPATH, study.run
as ``__main__``, and a timeout that kills the run."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from study_helpers import run_study, study_env

PROBE = """
import os, sys
print("cwd", os.getcwd(), flush=True)
print("flag", os.environ.get("FORKSERVER_PROBE"), flush=True)
print("path", sys.path[:2], flush=True)
print("main", sys.modules["__main__"].__spec__.name, flush=True)
{end}
"""


def both(*args: str, cwd: Path, env: dict[str, str] | None = None) -> tuple:
    os.environ["STUDY_TEST_FORKSERVER"] = "0"
    try:
        real = run_study(*args, cwd=cwd, env=env, timeout=120)
    finally:
        del os.environ["STUDY_TEST_FORKSERVER"]
    forked = run_study(*args, cwd=cwd, env=env, timeout=120)
    return real, forked


@pytest.mark.parametrize("args", [("--bogus",), ("/no/such/study.py",), ()])
def test_a_refused_command_line_is_answered_as_the_real_command_answers_it(args: tuple, tmp_path: Path) -> None:
    real, forked = both(*args, cwd=tmp_path)
    assert real.returncode == 2
    assert (forked.returncode, forked.stdout, forked.stderr) == (real.returncode, real.stdout, real.stderr)


@pytest.mark.parametrize("end, status", [("raise SystemExit(7)", 2), ("raise ValueError('from the study file')", 2),
                                         ("os._exit(5)", 5)])
def test_the_study_file_runs_in_the_callers_folder_environment_and_path(end: str, status: int,
                                                                        tmp_path: Path) -> None:
    extra = tmp_path / "extra"
    extra.mkdir()
    study = tmp_path / "probe.py"
    study.write_text(PROBE.format(end=end))
    env = study_env() | {"FORKSERVER_PROBE": "set", "PYTHONPATH": os.pathsep.join([str(extra), str(Path.cwd())])}
    real, forked = both(str(study), cwd=tmp_path, env=env)
    assert real.returncode == status
    assert (forked.returncode, forked.stdout, forked.stderr) == (real.returncode, real.stdout, real.stderr)
    assert forked.stdout.splitlines() == [f"cwd {tmp_path}", "flag set", f"path {[str(tmp_path), str(extra)]}",
                                          "main study.run"]


def test_a_run_past_its_timeout_is_killed(tmp_path: Path) -> None:
    study = tmp_path / "slow.py"
    marker = tmp_path / "still-running"
    study.write_text(f"import time\nprint('started', flush=True)\ntime.sleep(30)\nopen({str(marker)!r}, 'w')\n")
    with pytest.raises(subprocess.TimeoutExpired) as raised:
        run_study(str(study), cwd=tmp_path, timeout=3)
    assert "started" in raised.value.output
    assert run_study("--bogus", cwd=tmp_path, timeout=60).returncode == 2  # the server still answers
    assert not marker.exists()
