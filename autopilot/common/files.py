"""Files that survive a crash: atomic writes (old or new, never half) and their clean-up."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path


def _json_safe(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_json(path: Path, payload: dict) -> None:
    """Strict JSON (non-finite numbers become null), written atomically."""
    write_text_atomic(Path(path), json.dumps(_json_safe(payload), indent=2) + "\n")


def remove_orphaned_temporaries(path: Path) -> int:
    """Delete the temporary files write_text_atomic(path) left behind when killed mid-save (the
    file itself is whole: old or new). Run at start, before anything writes; returns how many."""
    removed = 0
    for tmp in Path(path).parent.glob(f".{Path(path).name}.*.tmp"):
        try:
            tmp.unlink()
            removed += 1
        except OSError:
            pass
    return removed


def write_text_atomic(path: Path, text: str) -> None:
    """Write to a temporary file in the same folder, flush it to the disk, rename it over path and
    flush the folder: a crash or power cut leaves the old file or the new one, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)  # the rename itself survives a power cut
    finally:
        os.close(dir_fd)
