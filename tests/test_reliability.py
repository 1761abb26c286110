"""What a run directory promises: --overwrite replaces all of a run (its evaluations too),
evaluation stops at the episode cap like training, plot-episode draws any method's
evaluation, and divergence messages say what works."""

import csv
import json

import pytest

from case_rl.agents.case import CASEConfig
from case_rl.errors import TrainingDivergedError
from case_rl.experiments.analysis import plot_episode
from case_rl.experiments.evaluate import evaluate
from case_rl.training.trainer import Trainer

from conftest import TINY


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
