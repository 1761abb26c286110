"""Bad input and damaged files give one clear error naming what was wrong and what is
accepted; a user's own env trains through the same API (issue: reliability)."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from case_rl.cli import main
from case_rl.envs import wrap
from case_rl.errors import CaseRLError, EnvError

REPO = Path(__file__).resolve().parents[1]


class _Base(gym.Env):
    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float64)

    def reset(self, *, seed=None, options=None):
        return np.zeros(2), {"cost": 0.0}

    def step(self, action):
        return np.zeros(2), 0.0, False, False, {"cost": 0.0}


def test_dict_observations_and_discrete_actions_are_refused_with_what_is_accepted():
    class DictObs(_Base):
        observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (2,))})

    class Discrete(_Base):
        action_space = gym.spaces.Discrete(3)

    with pytest.raises(EnvError, match="needs a 1-D Box of floats.*FlattenObservation"):
        wrap(DictObs())
    with pytest.raises(EnvError, match="continuous control.*Discrete"):
        wrap(Discrete())


def test_array_reward_is_refused():
    class ArrayReward(_Base):
        def step(self, action):
            return np.zeros(2), np.array([1.0, 2.0]), False, False, {"cost": 0.0}

    env = wrap(ArrayReward())
    env.reset(seed=0)
    with pytest.raises(EnvError, match="reward must be one number.*shape \\(2,\\)"):
        env.step(np.zeros(1))


def test_gymnasium_action_box_is_rescaled_and_an_unbounded_one_refused():
    seen = []

    class Wide(_Base):
        action_space = gym.spaces.Box(np.array([0.0]), np.array([4.0]), dtype=np.float64)

        def step(self, action):
            seen.append(float(action[0]))
            return super().step(action)

    env = wrap(Wide())
    assert env.action_space.low[0] == -1.0 and env.action_space.high[0] == 1.0
    env.reset(seed=0)
    for a in (-1.0, 0.0, 1.0):
        env.step(np.array([a]))
    assert seen == [0.0, 2.0, 4.0]

    class Unbounded(_Base):
        action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float64)

    with pytest.raises(EnvError, match="unbounded"):
        wrap(Unbounded())


def test_user_env_by_import_path_trains_and_evaluates(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # examples/ is importable from the repository root
    out = tmp_path / "run"
    assert main(["train", "--task", "examples.point_env:make_env", "--steps", "300",
                 "--algo", "sac-lag", "--quiet", "--out", str(out),
                 "--set", "train.start_learning_steps=100"]) == 0
    rows = (out / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 3  # 100-step episodes: the env's TimeLimit is the cap
    assert main(["eval", str(out), "--episodes", "1"]) == 0


def test_unknown_import_path_names_the_module():
    from case_rl.envs import get_spec

    with pytest.raises(CaseRLError, match="cannot import the env factory 'make' from module "
                                          "'no_such_module'"):
        get_spec("no_such_module:make")


def test_trainer_takes_an_env_object(tmp_path):
    import examples.point_env as point  # noqa: F401 (repo root on sys.path under pytest)
    from case_rl.algos import default_config
    from case_rl.training.trainer import Trainer

    cfg = default_config("td3-lag").with_overrides(
        ["train.total_steps=200", "train.start_learning_steps=100", "critic.hidden_units=16",
         "actor.hidden_units=16", "train.task=my-point"])
    Trainer(cfg, tmp_path / "r", show_progress=False, tensorboard=False,
            env=point.make_env()).train()
    assert len((tmp_path / "r" / "metrics.csv").read_text().splitlines()) == 3


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("r") / "run"
    assert main(["train", "--algo", "sac-lag", "--steps", "120", "--quiet", "--out", str(out),
                 "--set", "critic.hidden_units=16", "--set", "actor.hidden_units=16"]) == 0
    return out


def test_eval_with_zero_episodes_is_an_error(small_run, capsys):
    assert main(["eval", str(small_run), "--episodes", "0"]) == 2
    assert "--episodes must be >= 1, got 0" in capsys.readouterr().err


def test_out_that_is_a_file_or_under_a_file(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("x")
    for out, what in ((f, "is a file"), (f / "run", "is under")):
        assert main(["train", "--steps", "10", "--quiet", "--out", str(out)]) == 2
        assert what in capsys.readouterr().err


def test_truncated_config_json_names_the_file(small_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(small_run, run)
    text = (run / "config.json").read_text()
    (run / "config.json").write_text(text[: len(text) // 2])
    assert main(["eval", str(run)]) == 2
    err = capsys.readouterr().err
    assert "config.json: not valid JSON" in err and "truncated" in err


def test_truncated_metrics_row_names_file_and_line(small_run, tmp_path, capsys):
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(small_run, run)
    lines = (run / "metrics.csv").read_text().splitlines()
    assert len(lines) >= 3
    lines[2] = lines[2][:12]  # the second episode's row, cut short by a crash
    (run / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert main(["report", str(run)]) == 2
    err = capsys.readouterr().err
    assert "metrics.csv, line 3" in err and "cut short" in err
    assert main(["plot", str(run), "--out", str(tmp_path / "fig")]) == 2


def test_edited_meta_json_is_refused(small_run, tmp_path):
    from case_rl.deploy import DeployError, load

    art = tmp_path / "p.zip"
    assert main(["export", str(small_run), str(art)]) == 0
    with zipfile.ZipFile(art) as z:
        members = {n: z.read(n) for n in z.namelist()}
    meta = json.loads(members["meta.json"])
    meta["obs_dim"] = 99
    members["meta.json"] = json.dumps(meta).encode()
    bad = tmp_path / "edited.zip"
    with zipfile.ZipFile(bad, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    with pytest.raises(DeployError, match="meta.json does not match its checksum"):
        load(bad)
    del members["meta.json.sha256"]
    with zipfile.ZipFile(bad, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    with pytest.raises(DeployError, match="no meta.json.sha256"):
        load(bad)


def test_a_programming_error_keeps_its_traceback(monkeypatch):
    import case_rl.cli as cli

    def broken(args):
        raise ZeroDivisionError("a bug, not a user error")

    monkeypatch.setattr(cli, "cmd_tasks", broken)
    with pytest.raises(ZeroDivisionError):
        cli.main(["tasks"])


def test_sweep_treats_a_run_with_a_cut_row_as_unfinished(small_run, tmp_path):
    import shutil

    from case_rl.experiments.sweep import run_status

    run = tmp_path / "copy"
    shutil.copytree(small_run, run)
    assert run_status(run, 120) == "done"
    text = (run / "metrics.csv").read_text()
    last = text.rstrip("\n").rindex("\n") + 1
    (run / "metrics.csv").write_text(text[: last + 2])  # the last row cut inside env_steps
    assert run_status(run, 120) == "resume"  # its checkpoint restores the metrics


def test_every_user_env_api_break_is_one_clear_error():
    """scripts/probe_env_api.py's list: each break is a CaseRLError saying what was wrong,
    none is accepted or converted, none is a traceback of another kind."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "probe_env_api.py"
    spec = importlib.util.spec_from_file_location("probe_env_api", path)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    expected = {"string observation": "not an array of numbers", "string cost": "must be a "
                "number", "string reward": "must be a number", "None reward": "must be a number",
                "array terminated": "terminated must be a bool", "old 4-tuple step":
                "pre-0.26 Gym API", "reset returns a bare observation": "(observation, info)",
                "0-dimensional observation space": "1-D Box", "info is not a dict":
                "info must be a dict"}
    assert len(probe.CASES) >= 19
    for name, cls in probe.CASES:
        said = probe.probe(cls)  # raises if anything but a CaseRLError escapes
        assert said.startswith("error: "), f"{name}: {said}"
        if name in expected:
            assert expected[name] in said, f"{name}: {said}"
