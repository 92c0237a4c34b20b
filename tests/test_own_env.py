"""A researcher's own environment, as a new user meets it (issue 33): the printed continue / retry commands
reproduce the study as started, unsupported spaces and bad env_kwargs fail in the preflight, env_kwargs
and a user's registration module reach the workers, one MLflow experiment per study, the dry run shows
the resolved hyperparameters.

Real subprocess runs of ``python -m study.run`` with a real MLflow sqlite store and Tune storage in
``tmp_path``; one tiny real study (CartPole, 2 updates per seed)."""

from __future__ import annotations

import os
import shlex
import sys
import textwrap
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from records import names as N
from tests.study_helpers import run_study, study_env

ROOT = Path(__file__).resolve().parents[1]

OWN_ENVS = textwrap.dedent('''
    """The user's own environment module, imported by path in the driver and in every worker: a CartPole
    that never terminates (so an episode's return is its time limit), that writes where it was made and
    with which keyword argument into the file its ``log`` argument names, and whose constructor raises in
    a Ray worker while the flag file $OWN_ENV_FLAG exists (the preflight, in the driver, builds it fine)."""
    import os
    import sys

    import gymnasium as gym
    from gymnasium.envs.classic_control.cartpole import CartPoleEnv


    class OwnCartPole(CartPoleEnv):
        def __init__(self, log=None, note="", **kwargs):
            flag = os.environ.get("OWN_ENV_FLAG")
            if flag and os.path.exists(flag) and "default_worker" in sys.argv[0]:
                raise RuntimeError("failing on purpose in a Ray worker")
            super().__init__(**kwargs)
            if log:
                with open(log, "a") as handle:
                    handle.write(f"{'worker' if 'default_worker' in sys.argv[0] else 'driver'} {note}\\n")

        def step(self, action):
            obs, reward, terminated, truncated, info = super().step(action)
            self.steps_beyond_terminated = None  # no "already terminated" warning: it never ends early
            return obs.clip(-1.0, 1.0), 1.0, False, truncated, info


    if "OwnCartPole-v0" not in gym.registry:
        gym.register("OwnCartPole-v0", entry_point=OwnCartPole, max_episode_steps=500)
''')


def study_file(folder: Path, name: str, env_id: str, extra: str = "", threshold: str = "") -> Path:
    path = folder / f"{name}_study.py"
    path.write_text(textwrap.dedent(f"""
        STUDY = {{
            "name": "{name}", "env_id": "{env_id}", "preset": None, "seeds_per_trial": 2, "max_failures": 0,
            "report_every_steps": 0, "base": {{"eval_interval": 1400, "eval_episodes": 1}},
            {extra}
            "threshold": {{"p_grid": [1.0, 0.9, 0.75], "seeds": [0, 1, 2, 3], "budget_steps": 14000,
                           {threshold}}},
        }}
    """))
    return path


def env_with(folder: Path, **extra: str) -> dict[str, str]:
    env = study_env()
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(folder)])
    env.update(extra)
    return env


def experiments(folder: Path) -> dict[str, str]:
    client = MlflowClient(f"sqlite:///{folder / 'mlflow.db'}")
    return {e.name: e.experiment_id for e in client.search_experiments()}


def seed_runs(folder: Path, experiment: str) -> list[tuple[str, str, str]]:
    client = MlflowClient(f"sqlite:///{folder / 'mlflow.db'}")
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], f"tags.{N.TAG_ROLE} = '{N.ROLE_TRIAL}'", max_results=100)
    return sorted((r.data.tags[N.TAG_P], r.data.tags[N.TAG_SEED], r.data.tags[N.TAG_TRIAL_STATUS]) for r in runs)


def printed_command(stderr: str, lead: str) -> list[str]:
    """The command printed after ``lead`` (``Retry them with: `` / ``continue with: ``), as argv to run."""
    line = next(line for line in stderr.splitlines() if lead in line)
    words = shlex.split(line.split(lead, 1)[1])
    assert words[:3] == ["python", "-m", "study.run"], line
    return words[3:]


# ------------------------------------------------------------------------------------------------ item 1
def test_the_printed_retry_command_reproduces_the_study_and_a_bare_resume_is_refused(tmp_path: Path) -> None:
    """Item 1, and item 3 on the same tiny study: env_module (a .py next to the study file) and env_kwargs
    (max_episode_steps and the env's own arguments) reach gymnasium.make in the workers."""
    (tmp_path / "own_envs.py").write_text(OWN_ENVS)
    made = tmp_path / "made.txt"
    path = study_file(tmp_path, "own", "OwnCartPole-v0", extra=f'"env_module": "own_envs.py", "env_kwargs": '
                      f'{{"max_episode_steps": 37, "log": "{made}", "note": "kwargs-arrived"}},')
    flag = tmp_path / "fail"
    flag.touch()
    env = env_with(tmp_path, OWN_ENV_FLAG=str(flag))
    overrides = ["--name", "own-short", "--p-grid", "1", "0.75", "--seeds", "0", "1", "--budget-steps", "2800"]
    failed = run_study(str(path), *overrides, cwd=tmp_path, env=env, timeout=300)
    assert failed.returncode == 1, failed.stdout[-2000:] + failed.stderr[-3000:]
    argv = printed_command(failed.stderr, "Retry them with: ")
    assert ("note: all 2 failed trials failed with the same error (RuntimeError: failing on purpose in a Ray "
            "worker); if it is deterministic") in failed.stderr, failed.stderr[-2000:]
    # Every override is in it, and --resume; the defaults (tracking URI, storage) are not spelled out.
    assert argv[:1] == [str(path)] and argv[-1] == "--resume", argv
    assert " ".join(argv[1:-1]) == "--name own-short --budget-steps 2800 --seeds 0 1 --p-grid 1.0 0.75", argv

    # The same file resumed without its overrides: refused before Ray, with the exact command.
    bare = run_study(str(path), "--resume", cwd=tmp_path, env=env, timeout=120)
    assert bare.returncode == 2, bare.stdout[-2000:] + bare.stderr[-2000:]
    assert "no study 'own' to resume" in bare.stderr and shlex.join(argv) in bare.stderr, bare.stderr
    assert "own" not in experiments(tmp_path)
    # Under its name but without the other overrides: refused too, naming the command.
    partial = run_study(str(path), "--name", "own-short", "--resume", cwd=tmp_path, env=env, timeout=120)
    assert partial.returncode == 2 and shlex.join(argv) in partial.stderr, partial.stderr[-2000:]

    flag.unlink()
    made.unlink()
    again = run_study(*argv, cwd=tmp_path, env=env, timeout=300)
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-3000:]
    assert "nothing to resume" not in again.stdout
    # The retried study is the one started: 2 p x 2 seeds of 2800 steps, in its own experiment.
    assert seed_runs(tmp_path, "own-short") == [("0.75", "0", "completed"), ("0.75", "1", "completed"),
                                                ("1", "0", "completed"), ("1", "1", "completed")]
    assert "own" not in experiments(tmp_path)
    # env_kwargs in the workers: the env's own argument, and the time limit (an episode never terminates,
    # so every evaluation returns exactly max_episode_steps).
    lines = made.read_text().split("\n")
    assert {"driver kwargs-arrived", "worker kwargs-arrived"} <= set(lines), lines[:5]
    assert all(line.endswith("kwargs-arrived") for line in lines if line)
    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    exp = client.get_experiment_by_name("own-short")
    runs = client.search_runs([exp.experiment_id], f"tags.{N.TAG_ROLE} = '{N.ROLE_TRIAL}'")
    returns = {v.value for r in runs for v in client.get_metric_history(r.info.run_id, "eval_return")}
    assert returns == {37.0}, returns


# ------------------------------------------------------------------------------------------------ item 3
@pytest.mark.parametrize("extra, message", [
    ('"env_kwargs": {"no_such_argument": 1},',
     "error: env_kwargs: gymnasium.make('CartPole-v1') with env_kwargs {'no_such_argument': 1} failed: "),
    ('"env_kwargs": {"max_episode_steps": 0.5j},',
     "bad_study.py: env_kwargs={'max_episode_steps': 0.5j} is not allowed: a dict of gymnasium.make keyword arguments"),
    ('"env_module": "no_such_envs.py",', "error: env_module: cannot import the module '"),
    ('"env_module": "no_such_package_here",', "error: env_module: cannot import the module 'no_such_package_here'"),
    ('"env_module": "raising_envs.py",', "error: env_module: importing '"),
    ('"env_modul": "x.py",', "unknown key 'env_modul'; did you mean 'env_module'"),
], ids=["unknown kwarg", "complex value", "missing file", "missing module", "raising module",
        "misspelt key"])
def test_bad_env_kwargs_and_modules_are_one_error_line_before_ray(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                                 extra: str, message: str) -> None:
    from study.run import main

    (tmp_path / "raising_envs.py").write_text("raise RuntimeError('the module itself is broken')\n")
    path = study_file(tmp_path, "bad", "CartPole-v1", extra=extra)
    assert main([str(path), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("error: ") and err.count("\n") == 1, err


def test_a_registration_module_and_env_kwargs_pass_the_dry_run_and_reach_the_learner(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Without a registration module the id is unknown (as in the issue: it passed the dry run, then failed
    in every worker); with it, the dry run measures the registered env with its kwargs."""
    from study.run import main
    from study.spec import load_study
    from trainables.ppo.learner import make_learner
    from trainables.trial_config import split_params, trial_configs

    (tmp_path / "own_envs.py").write_text(OWN_ENVS)
    made = tmp_path / "made.txt"
    unregistered = study_file(tmp_path, "unregistered", "OwnCartPole-v0")
    assert main([str(unregistered), "--dry-run"]) == 2
    assert "error: env_id 'OwnCartPole-v0' is not a registered gymnasium environment" in capsys.readouterr().err
    path = study_file(tmp_path, "registered", "OwnCartPole-v0", extra=f'"env_module": "own_envs.py", "env_kwargs": '
                      f'{{"max_episode_steps": 37, "log": "{made}", "note": "dry"}},')
    assert main([str(path), "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "rough estimate" in out and made.read_text().count("driver dry") >= 2  # the preflight and the rate
    # Item 7: the dry run shows what every trial starts from, and how the environment is made.
    assert "  hyperparameters at p = 1 (no preset: the PPOConfig defaults, with the file's base):\n" in out
    assert "rollout_steps 1400, minibatch_size 96, update_epochs 1" in out and "eval_interval 1400, eval_episodes 1" in out
    assert (f"  environment: gymnasium.make('OwnCartPole-v0', max_episode_steps=37, log={str(made)!r}, note='dry') "
            f"after importing {tmp_path / 'own_envs.py'}\n") in out
    spec = load_study(path)
    assert spec.env_module == str(tmp_path / "own_envs.py") and spec.env_kwargs["max_episode_steps"] == 37
    params = {**spec.base_params(), "total_steps": 1400, "seeds": [0, 1]}
    learner = make_learner(trial_configs(params), env_factory=split_params(params)[1].env_factory())
    try:
        learner.train_iteration()
        assert learner.last_eval_return == [37.0, 37.0]  # every episode ends at the kwargs' time limit
    finally:
        learner.close()
    # A study without them keeps its trial params (and so its plans' fingerprints) as before.
    assert set(load_study(unregistered).base_params()) == {"env_id", "preset", "eval_interval", "eval_episodes"}


# ------------------------------------------------------------------------------------------------ item 2
@pytest.mark.parametrize("env_id, named", [
    ("CarRacing-v3", "observation space Box(0, 255, (96, 96, 3), uint8) is an image or other multi-dimensional Box"),
    ("Blackjack-v1", "observation space Tuple(Discrete(32), Discrete(11), Discrete(2)) is a Tuple space"),
    ("FrozenLake-v1", "observation space Discrete(16) is a Discrete space"),
], ids=["image", "tuple", "discrete"])
def test_an_unsupported_space_is_one_error_line_in_the_dry_run(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                              env_id: str, named: str) -> None:
    from study.run import main

    path = study_file(tmp_path, "spaces", env_id)
    assert main([str(path), "--dry-run"]) == 2
    captured = capsys.readouterr()
    assert captured.err == (f"error: {env_id}: {named}, which the learners do not support; supported: "
                            "observations: a flat Box, shape (n,); actions: Discrete(n) starting at 0, or a flat "
                            "Box, shape (n,), with finite bounds\n"), captured.err
    assert captured.out == ""  # nothing planned, nothing measured


def test_an_unsupported_action_space_is_refused_and_a_supported_one_passes(tmp_path: Path) -> None:
    import gymnasium as gym

    from study.preflight import PreflightError, check_env

    (tmp_path / "own_spaces_env.py").write_text(textwrap.dedent('''
        import gymnasium as gym
        import numpy as np

        class Unbounded(gym.Env):
            observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
            action_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)

        class FromOne(Unbounded):
            action_space = gym.spaces.Discrete(3, start=1)

        for name, cls in (("OwnUnbounded-v0", Unbounded), ("OwnFromOne-v0", FromOne)):
            if name not in gym.registry:
                gym.register(name, entry_point=cls, max_episode_steps=10)
    '''))
    module = str(tmp_path / "own_spaces_env.py")
    with pytest.raises(PreflightError, match=r"^OwnUnbounded-v0: action space Box\(-inf, inf, \(2,\), float32\) "
                                             r"has infinite bounds, which the learners do not support; supported"):
        check_env("OwnUnbounded-v0", None, module)
    with pytest.raises(PreflightError, match=r"^OwnFromOne-v0: action space Discrete\(3, start=1\) starts at 1, not 0"):
        check_env("OwnFromOne-v0", None, module)
    for supported in ("Pendulum-v1", "MountainCar-v0", "CartPole-v1"):
        check_env(supported)  # a flat Box or Discrete action, a flat Box observation: no error
    assert "OwnUnbounded-v0" in gym.registry


def test_an_unsupported_space_stops_a_real_run_before_ray(tmp_path: Path) -> None:
    import time

    path = study_file(tmp_path, "image", "CarRacing-v3")
    start = time.monotonic()
    result = run_study(str(path), "--smoke", cwd=tmp_path, timeout=120)
    seconds = time.monotonic() - start
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    assert result.stderr.startswith("error: CarRacing-v3: observation space Box(0, 255, (96, 96, 3), uint8)")
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert not (tmp_path / "ray_results").exists() and not (tmp_path / "mlflow.db").exists()  # before Ray, MLflow
    assert seconds < 60, seconds


# ------------------------------------------------------------------------------------------------ item 5
def test_a_second_study_of_the_same_name_with_another_storage_is_refused(tmp_path: Path) -> None:
    from study.preflight import STORAGE_TAG, claim_experiment
    from study.run import build_parser, record_start
    from study.spec import load_study

    path = study_file(tmp_path, "twin", "CartPole-v1")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    first, second = tmp_path / "first", tmp_path / "second"
    args = build_parser().parse_args([str(path), "--storage-path", str(first), "--seeds", "0", "1"])
    claim_experiment(uri, "twin", str(first), resume=False, has_state=False)  # what the first study's start does
    record_start(load_study(path, {"seeds": [0, 1]}), args, [str(path), "--seeds", "0", "1", "--storage-path",
                                                              str(first)], str(first))
    result = run_study(str(path), "--storage-path", str(second), "--tracking-uri", uri, cwd=tmp_path, timeout=120)
    assert result.returncode == 2, result.stdout[-2000:] + result.stderr[-2000:]
    assert result.stderr == (
        f"error: study 'twin' already has the MLflow experiment 'twin' at {uri}, run with the Tune storage {first}, "
        f"not this run's {second}: two studies of one name would mix their runs and reports; continue that one "
        f"with: python -m study.run {path} --seeds 0 1 --storage-path {first} --resume, or give this one another "
        "--name\n"), result.stderr
    client = MlflowClient(uri)
    experiment = client.get_experiment_by_name("twin")
    assert experiment.tags[STORAGE_TAG] == str(first) and client.search_runs([experiment.experiment_id]) == []
    assert sorted(p.name for p in (second / "twin").iterdir()) == [".lock"]  # only the lock it held while checking

    # The same storage is the same study; --resume with no state here moves the study (rebuilt from MLflow).
    claim_experiment(uri, "twin", str(first), resume=False, has_state=True)
    claim_experiment(uri, "twin", str(second), resume=True, has_state=False)
    assert client.get_experiment_by_name("twin").tags[STORAGE_TAG] == str(second)
    with pytest.raises(ValueError, match="run with the Tune storage .*second, not this run's .*first"):
        claim_experiment(uri, "twin", str(first), resume=True, has_state=True)  # first's own state: another study


def test_two_studies_started_together_claim_the_experiment_once(tmp_path: Path) -> None:
    import subprocess

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    code = ("import sys; from study.preflight import claim_experiment, PreflightError\n"
            "try:\n    claim_experiment(sys.argv[1], 'race', sys.argv[2], False, False)\n"
            "except PreflightError as exc:\n    print('refused', exc); sys.exit(2)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, uri, str(tmp_path / f"storage{i}")], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outcomes = sorted(p.wait(timeout=120) for p in procs)
    assert outcomes == [0, 2], [p.communicate() for p in procs]


# ------------------------------------------------------------------------------------------------ item 7
def test_the_readme_section_on_your_own_environment_is_true(tmp_path: Path) -> None:
    """Its minimal study file loads as written, the defaults it lists are the PPOConfig's, and the dry
    run's hyperparameter lines print those same values."""
    import re

    from study.run import hyperparameter_lines
    from study.spec import load_study
    from trainables.ppo.config import PPOConfig

    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Your own environment\n", 1)[1].split("\n## ", 1)[0]
    code = section.split("```python\n", 1)[1].split("```", 1)[0]
    path = tmp_path / "pendulum.py"
    path.write_text(code)
    spec = load_study(path)
    assert (spec.env_id, spec.preset, spec.threshold.budget_steps) == ("Pendulum-v1", None, 200_000)
    defaults = " ".join(section.split("**Inherited defaults**", 1)[1].split("\n- ", 1)[0].split())
    listed = dict(re.findall(r"`(\w+)` ([\d.e+-]+)", defaults))
    config = PPOConfig()
    assert set(listed) >= {"rollout_steps", "minibatch_size", "update_epochs", "d_model", "actor_lr", "gamma"}
    for key, text in listed.items():
        assert float(text) == getattr(config, key), (key, text)
    assert "and a budget (`total_steps`) of 500k env steps" in defaults and config.total_steps == 500_000
    shown = " ".join(hyperparameter_lines(spec))
    for key in listed:
        assert f"{key} {getattr(config, key)}" in shown, key
    for name in ("`Discrete(n)` starting at 0", "CarRacing-v3", "env_kwargs", "env_module", "Return bounds", "Cost"):
        assert name in section, name


# ------------------------------------------------------------------------------------ item 6 (study/ only)
def test_failed_tune_trials_are_counted_as_failed_not_as_stopped_by_asha(tmp_path: Path) -> None:
    from ray.tune import Result

    from study.stages.tune import asha_line

    def result(steps: int, error: Exception | None = None) -> Result:
        return Result(metrics={"env_steps": float(steps), "trial_id": f"t{steps}"}, checkpoint=None, error=error,
                      path=str(tmp_path / f"t{steps}"))

    both_failed = [result(0, RuntimeError("boom")), result(1400, RuntimeError("boom"))]
    assert asha_line(both_failed, 4200) == ("[tune] ASHA stopped 0 of 2 trials before 4.2k steps; 2 failed (not "
                                            "stopped by ASHA; named at the end)")
    # The rule it replaces counted every trial short of the budget: "stopped 2 of 2" for the same results.
    assert sum(1 for r in both_failed if r.metrics["env_steps"] < 4200) == 2
    mixed = [result(1400), result(4200), result(2800, RuntimeError("boom"))]
    assert asha_line(mixed, 4200) == ("[tune] ASHA stopped 1 of 3 trials before 4.2k steps; 1 failed (not stopped "
                                      "by ASHA; named at the end)")
    assert asha_line(mixed[:2], 4200) == "[tune] ASHA stopped 1 of 2 trials before 4.2k steps"


def test_the_settings_and_seeds_lines_say_what_a_preset_free_study_runs(tmp_path: Path) -> None:
    from study.run import plan
    from study.spec import load_study
    from study.stages.threshold import settings_line

    spec = load_study(study_file(tmp_path, "lines", "Pendulum-v1"), {"seeds": [0, 1, 2]})
    assert spec.seeds_per_trial == 2
    notes = plan(spec, ("threshold",))[0].notes
    assert "settings: baseline; 2 seed(s) per trial (and one of 1)" in notes, notes
    five = load_study(study_file(tmp_path, "three", "Pendulum-v1"), {"seeds": [0, 1, 2], "seeds_per_trial": 5})
    assert "settings: baseline; 3 seed(s) per trial" in plan(five, ("threshold",))[0].notes  # was "5 seed(s)"
    assert settings_line(spec, {}) == ("[threshold] settings: baseline (every p runs the p = 1 settings: the PPOConfig "
                                       "defaults (no preset) with the file's base)")
    assert settings_line(spec, {"1": {"update_epochs": 4}}) == ("[threshold] settings: baseline (every p runs the p = 1 "
                                                                "settings: {'update_epochs': 4})")
    hopper = load_study(ROOT / "search_spaces" / "hopper.py")
    assert settings_line(hopper, {}).endswith("settings: the 'paper' preset with the file's base)")


def test_a_registration_file_is_the_same_module_in_every_process(tmp_path: Path) -> None:
    """An env_module given as a .py file is imported under a name made from its path, the same in every
    process (a Ray worker unpickles the classes the file defines by that name); str hashes are not."""
    import subprocess

    module = tmp_path / "my_env.py"
    module.write_text("X = 1\n")
    code = f"from trainables.envs import load_env_module; print(load_env_module({str(module)!r}).__name__)"
    names = {subprocess.run([sys.executable, "-c", code], env={**study_env(), "PYTHONHASHSEED": seed},
                            capture_output=True, text=True, check=True).stdout.strip() for seed in ("1", "2")}
    assert len(names) == 1 and next(iter(names)).startswith("_study_env_"), names
