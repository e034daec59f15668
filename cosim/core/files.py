"""Atomic file writes (a reader sees the old file or the new one, never half of either)
and output directories checked before the work that fills them.

Every result, cache entry and training state is written through ``replacing``: the
writer fills a temporary file beside the target (same directory, so same file system;
the target's suffix kept last, so savez / savefig pick the right format), and only a
finished file replaces the target. A failed write leaves no temporary behind.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from cosim.core.errors import OutputError


@contextmanager
def replacing(path: Path) -> Iterator[Path]:
    """``with replacing(p) as tmp: write(tmp)`` -> ``tmp`` becomes ``p`` on success."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def writable_directory(path: Path) -> Path:
    """Create ``path`` if needed and prove it takes files; raises OutputError if not.

    Commands call this before their work, so a bad ``--out`` costs a line, not a run.
    Permission bits alone cannot tell (root ignores them, a read-only mount does not), so
    a probe file is written and removed.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputError(f"{path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise OutputError(f"{path}: cannot make a writable directory here "
                          f"({exc.strerror or exc})") from None
    return path


def write_text(path: Path, text: str) -> None:
    with replacing(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: Path, data: bytes) -> None:
    with replacing(path) as tmp:
        tmp.write_bytes(data)
