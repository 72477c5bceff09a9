"""A run's files, written in one place: recording.mcap (as recording.mcap.partial until the run ends)
and the truth files beside it, each replaced atomically so a failed run never leaves a mixed folder."""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from sim.recording import TRUTH_NOTES, RecordingWriter

RECORDING = "recording.mcap"
FLUSH_S = 0.1  # wall s: how long written messages may wait in memory before they go to disk


def atomic_write(path: Path, write) -> None:
    """write(tmp_path) then rename over path: readers see the old file or the new one, never half."""
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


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
        for m in msgs:
            if not isinstance(m, TRUTH_NOTES):
                self.writer.write_message(m)

    def flush(self) -> None:
        """The messages so far to disk, whole, at most FLUSH_S s of wall time after they were written (a
        flush per control tick would cost more than the writing)."""
        now = time.monotonic()
        if now - self._flushed >= FLUSH_S:
            self.writer.flush()
            self._flushed = now

    def close(self) -> None:
        """Close the recording; a run that stops here leaves recording.mcap.partial (readable)."""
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
