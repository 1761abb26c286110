"""Checkpoints: a run killed with SIGKILL resumes to the same metrics; damage is rejected."""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import TINY

from case_rl.agents.case import CASEConfig
from case_rl.training.checkpoint import CheckpointError
from case_rl.training.rundir import RunDirectoryError, RunLock, existing_run_files
from case_rl.training.trainer import Trainer


def _rows(path: Path) -> list[dict]:
    with (path / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


# tiny settings per algorithm for the kill tests. CASE only: the kill lands in the trainer's
# shared checkpoint code (atomic swap, fallback), and each baseline's own state round-trip
# is checked by its bit-exact resume test in tests/test_baselines.py
KILL_SETS = {"case": TINY}


def _cmd(out: Path, steps: int, resume: bool = False, algo: str = "case") -> list[str]:
    base = [sys.executable, "-m", "case_rl.cli", "train", "--quiet", "--steps", str(steps)]
    if resume:
        return base + ["--resume", str(out)]
    return base + ["--algo", algo, "--out", str(out), "--seed", "3"] + sum(
        (["--set", s] for s in KILL_SETS[algo]), [])


DETERMINISTIC = ["episode", "env_steps", "episode_return", "episode_cost", "violation_rate",
                 "filter_rate", "lagrange_multiplier", "model_nll", "value_loss",
                 "safety_loss"]


STEPS = 600


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """The uninterrupted run of each algorithm, made once and compared by every kill test
    (they share the seed and settings, so it is the same run)."""
    made = {}

    def get(algo: str) -> Path:
        if algo not in made:
            made[algo] = tmp_path_factory.mktemp(f"full-{algo}") / "run"
            subprocess.run(_cmd(made[algo], STEPS, algo=algo), check=True, timeout=600)
        return made[algo]

    return get


@pytest.mark.parametrize("algo", list(KILL_SETS))
def test_sigkill_then_resume_matches_uninterrupted(tmp_path, algo, full_run):
    steps = STEPS
    full, killed = full_run(algo), tmp_path / "killed"
    proc = subprocess.Popen(_cmd(killed, steps, algo=algo))
    deadline = time.time() + 300
    while time.time() < deadline:  # kill once a checkpoint beyond episode 2 exists
        if (killed / "metrics.csv").exists() and len(_rows(killed)) >= 3:
            break
        time.sleep(0.2)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    n_before = len(_rows(killed))
    assert n_before < len(_rows(full)), "the run finished before it could be killed"
    _resume_and_compare(full, killed, steps)


def _resume_and_compare(full: Path, interrupted: Path, steps: int) -> None:
    """Resume ``interrupted`` to the end; its metrics must equal the uninterrupted run's."""
    subprocess.run(_cmd(interrupted, steps, resume=True), check=True, timeout=600)
    a, b = _rows(full), _rows(interrupted)
    assert [r["episode"] for r in b] == [str(i) for i in range(1, len(b) + 1)]  # no gaps
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert {k: ra[k] for k in DETERMINISTIC} == {k: rb[k] for k in DETERMINISTIC}


@pytest.mark.parametrize("after_rows, extra_delay", [(2, 0.0), (3, 0.7)])
def test_ctrl_c_then_resume_matches_uninterrupted(tmp_path, after_rows, extra_delay,
                                                  full_run):
    """Ctrl-C (SIGINT) during a run, acting or updating: the episode finishes, its row is
    written, the checkpoint is at that boundary, and the resumed run equals a full one."""
    steps = STEPS
    full, stopped = full_run("case"), tmp_path / "stopped"
    proc = subprocess.Popen(_cmd(stopped, steps), stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline:
        if (stopped / "metrics.csv").exists() and len(_rows(stopped)) >= after_rows:
            break
        time.sleep(0.05)
    time.sleep(extra_delay)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode != 0 and "stopping after this episode" in err, err[-2000:]
    n_stopped = len(_rows(stopped))
    assert n_stopped < len(_rows(full)), "the run finished before it could be interrupted"
    _resume_and_compare(full, stopped, steps)


def test_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, capsys):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=60"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    assert (tmp_path / "checkpoint.old" / "manifest.json").exists()  # kept after the swap
    old_state = json.loads((tmp_path / "checkpoint.old" / "state.json").read_text())
    agent_file = tmp_path / "checkpoint" / "agent.eqx"
    agent_file.write_bytes(agent_file.read_bytes()[: agent_file.stat().st_size // 2])
    longer = cfg.with_overrides([f"train.total_steps={old_state['env_steps'] + 1}"])
    trainer = Trainer(longer, tmp_path, show_progress=False, tensorboard=False)
    from case_rl.training.checkpoint import maybe_resume

    assert maybe_resume(trainer)
    assert "checkpoint/agent.eqx: content does not match its checksum" in capsys.readouterr().err
    assert trainer.env_steps == old_state["env_steps"]  # the previous checkpoint's state
    # both damaged: a clear error, nothing guessed
    old_file = tmp_path / "checkpoint.old" / "buffer.npz"
    old_file.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="agent.eqx.*truncated or damaged"):
        Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train(resume=True)


def test_foreign_directory_and_existing_run(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=60"])
    (tmp_path / "checkpoint").mkdir()
    (tmp_path / "checkpoint" / "manifest.json").write_text("not json")
    with pytest.raises(CheckpointError, match="manifest.json: not valid JSON"):
        Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train(resume=True)
    with pytest.raises(RunDirectoryError, match="--resume"):
        Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()


def test_results_without_a_checkpoint_are_not_overwritten_unless_asked(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=60"])
    (tmp_path / "metrics.csv").write_text("episode,env_steps\n1,72\n")  # a run's results
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(RunDirectoryError,
                       match=r"already holds a run \(metrics.csv\).*--overwrite"):
        Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    assert (tmp_path / "metrics.csv").read_text().startswith("episode,env_steps\n1,72")
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train(overwrite=True)
    assert len(_rows(tmp_path)) >= 1 and (tmp_path / "final_params.eqx").exists()
    assert (tmp_path / "notes.txt").read_text() == "mine"  # only run files are replaced


def test_second_process_on_a_locked_run_directory_is_refused(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=60"])
    with RunLock(tmp_path):  # another process (here: another lock holder) owns the run
        with pytest.raises(RunDirectoryError, match=r"in use by another case-rl process \(pid"):
            Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
        assert existing_run_files(tmp_path) == []  # refused before writing anything
    # the lock is gone with its holder: the same directory now trains
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    assert (tmp_path / "final_params.eqx").exists()


def test_lock_of_a_killed_process_does_not_block(tmp_path):
    code = ("import time; from case_rl.training.rundir import RunLock; "
            f"RunLock({str(tmp_path)!r}).acquire(); print('locked', flush=True); time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    with pytest.raises(RunDirectoryError, match=f"pid {proc.pid}"):
        RunLock(tmp_path).acquire()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    RunLock(tmp_path).acquire().release()  # the stale lock file does not block


def test_metrics_lost_after_a_checkpoint_are_restored_on_resume(tmp_path):
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=150"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    full = _rows(tmp_path)
    assert len(full) >= 2
    # a crash that damaged metrics.csv: only the header survived
    (tmp_path / "metrics.csv").write_text((tmp_path / "metrics.csv").read_text().splitlines()[0])
    longer = cfg.with_overrides(["train.total_steps=300"])
    Trainer(longer, tmp_path, show_progress=False, tensorboard=False).train(resume=True)
    resumed = _rows(tmp_path)
    assert resumed[: len(full)] == full  # every row from the checkpoint is back
    assert [int(r["episode"]) for r in resumed] == list(range(1, len(resumed) + 1))
    assert len(resumed) > len(full)


def test_resume_of_a_run_logged_before_the_fused_updates(tmp_path):
    # an older run's metrics.csv has time_critics and time_actor instead of time_updates
    cfg = CASEConfig().with_overrides(TINY + ["train.total_steps=150"])
    Trainer(cfg, tmp_path, show_progress=False, tensorboard=False).train()
    rows = _rows(tmp_path)
    old_cols = [c for c in rows[0] if c != "time_updates"] + ["time_critics", "time_actor"]
    for name in ("metrics.csv", "checkpoint/metrics.csv"):
        with (tmp_path / name).open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=old_cols)
            w.writeheader()
            for r in rows:
                w.writerow({**{k: v for k, v in r.items() if k != "time_updates"},
                            "time_critics": "1.5", "time_actor": "2.0"})
    from case_rl.training import checkpoint
    manifest = json.loads((tmp_path / "checkpoint" / "manifest.json").read_text())
    manifest["metrics.csv"] = checkpoint._sha256(tmp_path / "checkpoint" / "metrics.csv")
    (tmp_path / "checkpoint" / "manifest.json").write_text(json.dumps(manifest))
    cfg2 = cfg.with_overrides(["train.total_steps=300"])
    Trainer(cfg2, tmp_path, show_progress=False, tensorboard=False).train(resume=True)
    after = _rows(tmp_path)
    assert len(after) > len(rows)
    assert all(float(r["time_updates"]) == 3.5 for r in after[:len(rows)])
