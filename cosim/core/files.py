"""Atomic file writes: a reader sees the old file or the new one, never half of either.

Every result, cache entry and training state is written through ``replacing``: the
writer fills a temporary file beside the target (same directory, so same file system;
the target's suffix kept last, so savez / savefig pick the right format), and only a
finished file replaces the target. A failed write leaves no temporary behind.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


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


def write_text(path: Path, text: str) -> None:
    with replacing(path) as tmp:
        tmp.write_text(text)


def write_bytes(path: Path, data: bytes) -> None:
    with replacing(path) as tmp:
        tmp.write_bytes(data)
