"""Build a folder beside its destination and swap it in only when complete.

A failed or interrupted build never leaves output that looks finished; leftovers of killed builds are removed.

A build works in ``.<name>.tmp-<pid>-<6 hex>`` next to ``<name>`` and holds an exclusive ``flock`` on that
folder for its whole life; the kernel drops the lock when the process dies, even by ``kill -9``. An
overwrite moves the old output to ``.<name>.old-<pid>-<6 hex>`` for the moment of the swap. Before a build
starts, such leftovers of the same destination are removed when their builder is gone: no process holds
the folder's lock (a live builder on any machine sharing the filesystem does) and the pid in the name is
not running here (which covers the instant between creating the folder and locking it). Folders of any
other name are never touched.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def _leftover_pattern(out: Path) -> re.Pattern[str]:
    return re.compile(rf"\.{re.escape(out.name)}\.(?P<kind>tmp|old)-(?P<pid>\d+)-[0-9a-f]{{6}}")


def _pid_running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _unlocked(folder: Path) -> bool:
    """True if no process holds ``folder``'s flock (taking it for an instant to find out)."""
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return False
    finally:
        os.close(fd)  # closing releases a lock taken here
    return True


def clean_leftovers(out: Path) -> list[Path]:
    """Remove the ``.tmp`` / ``.old`` folders of killed builds of ``out`` (see the module docstring)."""
    pattern = _leftover_pattern(out)
    removed = []
    if not out.parent.is_dir():
        return removed
    for entry in sorted(out.parent.iterdir()):
        match = pattern.fullmatch(entry.name)
        if not match or entry.is_symlink() or not entry.is_dir():
            continue
        if _pid_running(int(match["pid"])) or not _unlocked(entry):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        removed.append(entry)
    return removed


@contextmanager
def atomic_directory(out: Path) -> Iterator[Path]:
    """Yield a fresh temporary folder next to `out`; on success it replaces `out`, on error it is removed.

    Leftovers of killed builds of `out` are removed first; the temporary folder is locked while in use.
    """
    clean_leftovers(out)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:6]}"
    tmp = out.parent / f".{out.name}.tmp-{tag}"
    tmp.mkdir(parents=True)
    fd = os.open(tmp, os.O_RDONLY | os.O_DIRECTORY)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        yield tmp
        if out.exists():  # overwrite: swap in the new build, then drop the old one
            old = out.parent / f".{out.name}.old-{tag}"
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)
