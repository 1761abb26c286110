"""Ownership of a run directory: one ``case-rl train`` at a time, and no silent overwrite.

The lock is an OS file lock (``fcntl.flock``) on ``RUN_DIR/.case-rl.lock``: the kernel drops
it when the process ends however it ends, so a stale lock cannot block a later run; the
file also records the owner's pid for the error message.
"""

from __future__ import annotations

import fcntl
import os
import shutil
from pathlib import Path

from case_rl.errors import CaseRLError

LOCK_NAME = ".case-rl.lock"
# what a run writes: a directory holding any of these already holds (part of) a run
RUN_FILES = ("config.json", "metrics.csv", "final_params.eqx", "checkpoint", "checkpoint.old",
             "checkpoint.tmp", "tensorboard", "spaces.json")


class RunDirectoryError(CaseRLError, RuntimeError):
    """The run directory is in use by another process, or holds a run already."""


class RunLock:
    def __init__(self, out_dir: Path):
        self.path = Path(out_dir) / LOCK_NAME
        self._fd = None

    def acquire(self) -> RunLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunDirectoryError(
                f"{self.path.parent} is in use by another case-rl process (pid {owner}); "
                "wait for it to finish or choose another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
        return False


def existing_run_files(out_dir: Path) -> list[str]:
    """The run's files present in ``out_dir``, with the evaluations of it (``eval*/``
    directories holding an ``eval.json``, written by ``case-rl eval``)."""
    out_dir = Path(out_dir)
    evals = sorted(p.name for p in out_dir.glob("eval*") if (p / "eval.json").exists()) \
        if out_dir.is_dir() else []
    return [name for name in RUN_FILES if (out_dir / name).exists()] + evals


def clear_run(out_dir: Path) -> None:
    """Remove what an earlier run wrote (``--overwrite``); other files are left alone."""
    for name in existing_run_files(out_dir):
        path = Path(out_dir) / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()


def check_run_path(out_dir: Path) -> Path:
    """A run directory must be a directory, or creatable: not a file, nor under one."""
    for p in (out_dir, *out_dir.parents):
        if p.exists() and not p.is_dir():
            what = "is a file" if p == out_dir else f"is under {p}, which is a file"
            raise RunDirectoryError(f"run directory {out_dir} {what}; choose another --out")
    return out_dir
