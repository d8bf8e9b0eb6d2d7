"""Replacing a directory atomically: write everything beside it, then rename it into place.

``with atomic_directory(path) as tmp:`` yields an empty temporary directory
``.NAME.tmp-PID-TAG`` beside ``path``; when the block ends without an exception it becomes
``path`` (an existing ``path`` is moved aside to ``.NAME.old-TAG`` for the swap and then
removed), otherwise it is deleted. A process killed inside the block leaves its temporary
directory behind; the next ``atomic_directory(path)`` removes those whose process is gone.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import uuid
from pathlib import Path


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists, but belongs to someone else
    return True


def remove_stale_temporaries(path: Path) -> None:
    """Removes ``.NAME.tmp-*`` directories beside path left by killed writers.

    A temporary directory named with the id of a live process (a write in progress) is kept.
    ``.NAME.old-*`` (a previous version moved aside) is removed only when path itself exists,
    so the only copy is never lost.
    """
    prefix = f".{path.name}.tmp-"
    for entry in path.parent.glob(f"{prefix}*"):
        pid, sep, _ = entry.name[len(prefix):].partition("-")
        if sep and pid.isdigit() and _process_alive(int(pid)):
            continue
        shutil.rmtree(entry, ignore_errors=True)
    if path.exists():
        for entry in path.parent.glob(f".{path.name}.old-*"):
            shutil.rmtree(entry, ignore_errors=True)


@contextlib.contextmanager
def atomic_directory(path: Path):
    """Yields a temporary directory that replaces ``path`` when the block succeeds."""
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
    tmp = path.parent / f".{path.name}.tmp-{tag}"
    try:
        tmp.mkdir()
        yield tmp
        if path.exists():
            old = path.parent / f".{path.name}.old-{tag}"
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
