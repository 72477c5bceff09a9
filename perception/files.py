"""The project's files: YAML inputs (scenarios, sweeps, topic maps, machine tables) read with one-line errors,
and outputs written atomically.

Each caller passes its own error class, so a bad file ends its command the way the rest of its input does.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import yaml

MAX_YAML_BYTES = 1_000_000   # a hand-written configuration file is a few kB; a larger one is not one


def read_yaml(path: str | Path, error: type[Exception], what: str, max_bytes: int = MAX_YAML_BYTES) -> Any:
    """The decoded YAML of a configuration file; `error(f"{path}: ...")` naming what is wrong otherwise.

    `what` names the file in the message ("scenario", "sweep", "topic map"): a missing file, a folder or FIFO
    (whose read would block), a file over max_bytes, unreadable or non-UTF-8 bytes, invalid YAML (with its line),
    and nesting too deep to decode each give one line."""
    p = Path(path)
    try:
        if not p.exists():
            raise error(f"{p}: no such {what} file")
        if not p.is_file():
            raise error(f"{p}: not a regular file")
        size = p.stat().st_size
        if size > max_bytes:
            raise error(f"{p}: {size:,} bytes is too large for a {what} (at most {max_bytes:,})")
        return yaml.safe_load(p.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise error(f"{p}: not valid YAML{f' at line {mark.line + 1}' if mark else ''}") from None
    except (OSError, UnicodeDecodeError) as exc:
        why = getattr(exc, "strerror", None) or exc.__class__.__name__
        raise error(f"{p}: cannot read the {what} ({why})") from None
    except RecursionError:
        raise error(f"{p}: nested too deeply to be a {what}") from None


def _umask() -> int:
    """The process's umask: from /proc where Linux gives it, else set and restored at once."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write(path: str | Path, write) -> Path:
    """Run write(tmp_path) on a temporary file beside `path` (same suffix), then os.replace it into place: a
    failure never leaves a half-written or corrupted output, and the temporary is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        # mkstemp makes the file owner-only; an output gets the mode a new file from open() would (0666 less
        # the umask, read without changing it)
        os.chmod(tmp, 0o666 & ~_umask())
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
