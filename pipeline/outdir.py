"""All-or-nothing run folders, one run at a time.

A run writes into a staging folder beside its target (same file system) and its files move in only when it
succeeded; files it replaces are kept aside until every move went through, and put back if one fails. So a
failed or refused run leaves the earlier results complete and untouched, and no empty folder. A lock file
beside the target keeps a second run out while one is writing; a lock left by a killed run (its process is
gone) is taken over. An interrupted run keeps its staging folder as `<target>.interrupted` (with the
recording finished up to the interrupt), and the target is left as it was.
"""
from __future__ import annotations

import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


class OutputError(ValueError):
    """An output folder that cannot be used; one line naming it."""


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived; code is the shell's exit status for it (130, 143)."""

    def __init__(self, name: str, code: int):
        super().__init__(name)
        self.name, self.code = name, code


SIM_OUTPUTS = ("recording.mcap", "truth.json", "truth_terrain.npz", "truth_trajectory.npz")
MONITOR_OUTPUTS = ("metrics.json", "report.md", "plots")
FRESH_LOCK_S = 5.0  # an empty lock file younger than this belongs to a run that is just starting


def superseded(staged: set[str]) -> tuple[str, ...]:
    """Earlier outputs that a run's new files make stale: a new recording supersedes everything derived
    from the old one, new metrics the old monitoring outputs."""
    if staged & set(SIM_OUTPUTS):
        return SIM_OUTPUTS + MONITOR_OUTPUTS
    if staged & set(MONITOR_OUTPUTS):
        return MONITOR_OUTPUTS
    return ()


def check_target(target: Path) -> None:
    """Refuse a target that is a file or lies under one, before anything is written."""
    if target.name in ("", ".", ".."):
        raise OutputError(f"{str(target) or repr('')}: give --out a folder name (not the current or parent folder)")
    if target.exists() and not target.is_dir():
        raise OutputError(f"{target}: is a file, not a folder (choose another --out)")
    for p in target.parents:
        if p.exists():
            if not p.is_dir():
                raise OutputError(f"{target}: {p} is a file, not a folder (choose another --out)")
            break


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _lock(lock: Path, target: Path) -> None:
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                text = lock.read_text().strip()
                pid = int(text or "0")
                young = not text and time.time() - lock.stat().st_mtime < FRESH_LOCK_S
            except (OSError, ValueError):
                pid, young = 0, True
            if young or (pid and _pid_alive(pid)):
                who = f"pid {pid}" if pid else "just starting"
                raise OutputError(f"{target}: another extwin run ({who}) is writing there; wait for it or "
                                  f"choose another --out") from None
            lock.unlink(missing_ok=True)  # left by a killed run
            continue
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        return
    raise OutputError(f"{target}: cannot take the lock {lock}")


def _commit(stage: Path, target: Path) -> None:
    """Move every staged file into target; on any failure put back what was there and say so."""
    files = sorted(p for p in stage.rglob("*") if p.is_file() and ".replaced" not in p.relative_to(stage).parts)
    aside = stage / ".replaced"
    moved: list[tuple[Path, Path | None]] = []
    stale = [target / n for n in superseded({f.relative_to(stage).parts[0] for f in files})
             if (target / n).exists()]
    cleared: list[Path] = []
    try:
        target.mkdir(parents=True, exist_ok=True)
        aside.mkdir(exist_ok=True)
        for old in stale:  # earlier outputs of the same kind go aside: no mix of two runs' files
            os.replace(old, aside / (".stale-" + old.name))
            cleared.append(old)
        for src in files:
            rel = src.relative_to(stage)
            dest = target / rel
            if dest.is_dir():
                raise OutputError(f"{dest}: a folder is in the way of an output file")
            dest.parent.mkdir(parents=True, exist_ok=True)
            backup = None
            if dest.exists():
                backup = aside / rel
                backup.parent.mkdir(parents=True, exist_ok=True)
                os.replace(dest, backup)
            try:
                os.replace(src, dest)
            except OSError:
                if backup is not None:
                    os.replace(backup, dest)
                raise
            moved.append((dest, backup))
    except (OSError, OutputError) as exc:
        for dest, backup in reversed(moved):
            if backup is not None:
                os.replace(backup, dest)
            else:
                dest.unlink(missing_ok=True)
        for old in reversed(cleared):
            os.replace(aside / (".stale-" + old.name), old)
        why = exc if isinstance(exc, OutputError) else exc.strerror or type(exc).__name__
        raise OutputError(f"{target}: cannot write the outputs ({why}); the earlier results are untouched") from None


@contextmanager
def staged_output(target: str | Path) -> Iterator[Path]:
    """Yield a staging folder for a run into target; its files replace target's only if the run succeeds."""
    target = Path(target)
    check_target(target)
    parent = target.parent if str(target.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{target}: cannot create {parent} ({exc.strerror})") from None
    lock = parent / f".{target.name}.lock"
    try:
        _lock(lock, target)
    except OSError as exc:  # permission, a read-only or full file system, a path under /proc ...
        raise OutputError(f"{target}: cannot write beside it in {parent} ({exc.strerror or type(exc).__name__})") \
            from None
    stage = parent / f".{target.name}.staging-{os.getpid()}"
    try:
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir()
        try:
            yield stage
        except (KeyboardInterrupt, Interrupted):
            kept = parent / f"{target.name}.interrupted"
            shutil.rmtree(kept, ignore_errors=True)
            os.replace(stage, kept)
            raise
        _commit(stage, target)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
        lock.unlink(missing_ok=True)

