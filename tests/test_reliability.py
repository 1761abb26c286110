"""What a run directory promises: --overwrite replaces all of a run (its evaluations too),
evaluation stops at the episode cap like training, plot-episode draws any method's
evaluation, and divergence messages say what works."""

import csv
import json

import pytest
from conftest import TINY

from case_rl.agents.case import CASEConfig
from case_rl.errors import TrainingDivergedError
from case_rl.experiments.analysis import plot_episode
from case_rl.experiments.evaluate import evaluate
from case_rl.training.trainer import Trainer


def _train(out, extra=()):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=60", *extra])
    return Trainer(cfg, out, show_progress=False, tensorboard=False).train()


def test_overwrite_removes_the_previous_runs_evaluations(tmp_path):
    run = _train(tmp_path / "run")
    evaluate(run, episodes=1)
    evaluate(run, episodes=1, tag="x")
    (run / "notes.txt").write_text("mine")  # not a run file: kept
    assert (run / "eval" / "eval.json").exists() and (run / "eval-x" / "eval.json").exists()
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=60"])
    with pytest.raises(Exception, match=r"already holds a run \(.*eval, eval-x\)"):
        Trainer(cfg, run, show_progress=False, tensorboard=False).train()
    Trainer(cfg, run, show_progress=False, tensorboard=False).train(overwrite=True)
    assert not (run / "eval").exists() and not (run / "eval-x").exists()
    assert (run / "notes.txt").read_text() == "mine"


def test_eval_stops_at_the_episode_cap_of_an_env_that_never_ends(tmp_path):
    # PointEnv without its TimeLimit never terminates nor truncates
    run = _train(tmp_path / "run", ["train.task=examples.point_env:PointEnv",
                                    "train.max_episode_steps=25", "train.total_steps=25"])
    out = evaluate(run, episodes=2)
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode_length"]) for r in rows] == [25, 25]
    with (out / "telemetry.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 50


def test_plot_episode_draws_an_evaluation_without_a_safety_value(tmp_path):
    run = _train(tmp_path / "run")
    out = evaluate(run, episodes=1, use_filter=False)
    meta = json.loads((out / "eval.json").read_text())
    meta.update(algo="sac-lag", eps_safe=None)  # what a baseline's evaluation writes
    (out / "eval.json").write_text(json.dumps(meta))
    rows = list(csv.DictReader((out / "telemetry.csv").open()))
    for r in rows:
        r["worst_safety_value"] = "nan"
    with (out / "telemetry.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    paths = plot_episode(out, 0, tmp_path / "ep")
    assert all(p.stat().st_size > 1000 for p in paths)


def test_divergence_message_says_how_to_retry(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=2000", "critic.learning_rate=1e30",
                                              "actor.cost_limit=0.0"])
    with pytest.raises(TrainingDivergedError) as err:
        Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False).train()
    msg = str(err.value)
    assert "critics:" in msg and "resume it with other settings" not in msg
    assert "start a new run" in msg and "--resume' continues with the same config" in msg


def test_command_line_names_the_option_the_user_typed(tmp_path, capsys):
    from case_rl.cli import main

    assert main(["train", "--steps", "0", "--out", str(tmp_path / "r")]) == 2
    assert "--steps must be >= 1" in capsys.readouterr().err
    assert main(["eval", str(tmp_path / "missing")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    run = _train(tmp_path / "run")
    assert main(["train", "--resume", str(run), "--overwrite"]) == 2
    assert "--overwrite replaces a run and --resume continues it" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--steps", "10"]) == 2
    assert "is below the" in capsys.readouterr().err


def test_second_ctrl_c_stops_at_once(tmp_path):
    """Inside a long compiled update the Python-level handler cannot run; the second
    Ctrl-C must still end the process within seconds."""
    import os
    import signal
    import subprocess
    import sys
    import time

    sets = [x for s in TINY + ["train.updates_per_episode=200000", "train.total_steps=1000"]
            for x in ("--set", s)]
    proc = subprocess.Popen([sys.executable, "-m", "case_rl.cli", "train", "--quiet",
                             "--out", str(tmp_path / "run"), *sets],
                            stderr=subprocess.PIPE, text=True, env={**os.environ})
    try:
        t0 = time.time()
        while not (tmp_path / "run" / "metrics.csv").exists() and time.time() - t0 < 120:
            time.sleep(0.5)
        time.sleep(8)  # inside the first episode's update (200 000 fused pairs)
        proc.send_signal(signal.SIGINT)
        time.sleep(1)
        proc.send_signal(signal.SIGINT)
        t1 = time.time()
        proc.wait(timeout=60)
        assert time.time() - t1 < 15, "the second Ctrl-C did not stop the run at once"
        assert proc.returncode in (-signal.SIGINT, 130)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_absurd_critics_are_named_not_lambda(tmp_path):
    # 1e6 keeps the critics finite but their safety values leave [0, 10] at once
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=2000",
                                              "critic.learning_rate=1e6"])
    with pytest.raises(TrainingDivergedError, match=r"critics: .*safety values far outside"):
        Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False).train()


def test_divergence_from_extreme_rewards_blames_the_data(tmp_path):
    import gymnasium as gym

    from examples.point_env import PointEnv

    class HugeReward(gym.Wrapper):
        def step(self, action):
            obs, r, term, trunc, info = self.env.step(action)
            return obs, 1e38, term, trunc, info

    env = gym.wrappers.TimeLimit(HugeReward(PointEnv()), max_episode_steps=30)
    cfg = CASEConfig().with_overrides(TINY + ["train.task=huge-reward", "train.total_steps=300"])
    with pytest.raises(TrainingDivergedError, match=r"the data are the cause: the replay "
                       r"buffer's rewards reach \|x\| = 1e\+38"):
        Trainer(cfg, tmp_path / "run", show_progress=False, tensorboard=False,
                env=env).train()


def _tb_events(run):
    import struct

    from tensorboardX.proto import event_pb2

    events = []
    for f in sorted((run / "tensorboard").iterdir()):
        data, i = f.read_bytes(), 0
        while i < len(data):
            (n,) = struct.unpack("<Q", data[i:i + 8])
            ev = event_pb2.Event()
            ev.ParseFromString(data[i + 12:i + 12 + n])
            events.append(ev)
            i += 12 + n + 4
    return events


def test_resume_purges_the_tensorboard_points_after_the_checkpoint(tmp_path):
    from case_rl.training.logger import RunLogger

    cfg = CASEConfig()
    log = RunLogger(tmp_path, ["episode", "env_steps", "x"], cfg, True)
    for step in (100, 200, 300):  # 300: written after the checkpoint at 200, then killed
        log.write({"episode": step // 100, "env_steps": step, "x": 1.0})
    log.close()
    log = RunLogger(tmp_path, ["episode", "env_steps", "x"], cfg, True, resume_rows=2,
                    resume_step=200)
    log.write({"episode": 3, "env_steps": 300, "x": 2.0})
    log.close()
    starts = [e.step for e in _tb_events(tmp_path)
              if e.HasField("session_log") and e.session_log.status == e.session_log.START]
    assert starts == [201]  # TensorBoard drops the first process's points from step 201


def _rezip(members, path):
    import hashlib
    import zipfile

    meta = json.loads(members["meta.json"])
    meta["sha256"] = {k: hashlib.sha256(members[k]).hexdigest() for k in meta["sha256"]}
    members["meta.json"] = json.dumps(meta).encode()
    members["meta.json.sha256"] = hashlib.sha256(members["meta.json"]).hexdigest().encode()
    with zipfile.ZipFile(path, "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    return path


def test_artifact_errors_are_one_line(tiny_runs, tmp_path):
    import zipfile

    from case_rl.deploy import DeployError, load
    from case_rl.errors import CaseRLError
    from case_rl.experiments.export import export_agent

    (tmp_path / "adir").mkdir()
    with pytest.raises(CaseRLError, match="is a directory; give the artifact's file path"):
        export_agent(tiny_runs["case-s0"], tmp_path / "adir")
    assert not list(tmp_path.glob("*.tmp"))
    art = export_agent(tiny_runs["case-s0"], tmp_path / "policy.zip")
    with pytest.raises(DeployError, match="is a directory"):
        load(tmp_path / "adir")
    with zipfile.ZipFile(art) as z:
        members = {n: z.read(n) for n in z.namelist()}
    garbage = _rezip({**members, "act.jaxexport": b"garbage" * 10}, tmp_path / "g.zip")
    with pytest.raises(DeployError, match="compiled decision cannot be read"):
        load(garbage)
    meta = json.loads(members["meta.json"])
    meta["obs_dim"] = "abc"
    bad = _rezip({**members, "meta.json": json.dumps(meta).encode()}, tmp_path / "m.zip")
    with pytest.raises(DeployError, match="obs_dim, act_dim, action_low, action_high .*must "
                       "be numbers"):
        load(bad)


def test_malformed_manifest_is_a_checkpoint_error(tmp_path):
    from case_rl.training.checkpoint import CheckpointError, validate

    run = _train(tmp_path / "run")
    (run / "checkpoint" / "manifest.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="not a checkpoint manifest"):
        validate(run / "checkpoint")


def test_export_reads_no_env_code_and_deploy_gives_env_units(tmp_path, monkeypatch):
    """A run on a user env whose box is [-2, 2]: export takes the sizes from spaces.json
    (the env's factory is never called), deploy maps actions into the env's units."""
    import numpy as np

    import examples.point_env as point
    from case_rl.deploy import load
    from case_rl.experiments.export import export_agent

    run = _train(tmp_path / "run", ["train.task=examples.point_env:make_env",
                                    "train.total_steps=100"])
    assert json.loads((run / "spaces.json").read_text())["env_action_high"] == [2.0]

    def boom():
        raise AssertionError("export imported and called the env factory")

    monkeypatch.setattr(point, "make_env", boom)
    from case_rl.envs import registry

    monkeypatch.setattr(registry, "_REGISTRY", {})  # nothing cached either
    art = export_agent(run, tmp_path / "p.zip")
    policy = load(art)
    action, info = policy.act(np.array([0.1, 0.0]))
    np.testing.assert_allclose(info["env_action"], 2.0 * action, atol=1e-6)  # [-2, 2] box
    np.testing.assert_allclose(policy.to_env_units([-1.0]), [-2.0])
