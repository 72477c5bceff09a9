"""A run's files, written in one place: recording.mcap (as recording.mcap.partial until the run ends)
and the truth files beside it, each replaced atomically so a failed run never leaves a mixed folder."""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from perception.files import atomic_write
from sim.recording import TRUTH_NOTES, RecordingWriter

RECORDING = "recording.mcap"
FLUSH_S = 0.1  # wall s: how long written messages may wait in memory before they go to disk


@contextmanager
def signals_deferred():
    """Hold SIGINT and SIGTERM while the block runs, then deliver them: a record goes to the file whole.

    Why: a signal during the write(2) of a large camera record runs its handler mid-write (Python retries
    EINTR only when the handler returns), so the raised KeyboardInterrupt left half a record behind and the
    footer written after it could not be read. Outside the main thread signals cannot be handled anyway.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = {s: signal.signal(s, lambda signum, frame: held.append(signum))
                for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        for s in dict.fromkeys(held):
            signal.raise_signal(s)


class RunOutputs:
    """The recorder of one run: messages into the MCAP as they come, truth files at the end."""

    def __init__(self, out_dir: str | Path, metadata: dict):
        self.dir = Path(out_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.partial = self.dir / (RECORDING + ".partial")
        self.writer = RecordingWriter(self.partial, metadata)
        self._flushed = time.monotonic()

    def write(self, msgs: list) -> None:
        """Record the messages (truth notes are not part of the log)."""
        with signals_deferred():
            for m in msgs:
                if not isinstance(m, TRUTH_NOTES):
                    self.writer.write_message(m)

    def flush(self) -> None:
        """The messages so far to disk, whole, at most FLUSH_S s of wall time after they were written (a
        flush per control tick would cost more than the writing)."""
        now = time.monotonic()
        if now - self._flushed >= FLUSH_S:
            with signals_deferred():
                self.writer.flush()
            self._flushed = now

    def close(self) -> None:
        """Close the recording; a run that stops here leaves recording.mcap.partial (readable)."""
        with signals_deferred():
            self.writer.close()

    def finish(self, truth) -> None:
        """Close the recording under its final name and write the truth files beside it."""
        self.close()
        os.replace(self.partial, self.dir / RECORDING)
        atomic_write(self.dir / "truth.json", lambda p: p.write_text(json.dumps(truth.truth_json(), indent=1)))
        atomic_write(self.dir / "truth_terrain.npz", lambda p: save_npz(p, truth.terrain_arrays()))
        atomic_write(self.dir / "truth_trajectory.npz", lambda p: save_npz(p, truth.trajectory_arrays()))


def save_npz(path: Path, arrays: dict) -> None:
    """Compressed .npz at exactly this path (numpy would append .npz to a temporary name)."""
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
