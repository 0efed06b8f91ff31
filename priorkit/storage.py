"""Where runs write: the output folder's exclusive lock.

An extract holds an OS file lock (``fcntl.flock``) on ``.priorkit.lock`` in its output folder for the
whole run. The kernel drops the lock with the process, so a killed run (even ``kill -9``) never leaves a
stale lock; the file itself stays and only says who held it last. A second run into the same folder
fails at once with the holder's pid and host. Only the run holding the lock ever removes temporary
files there.

``flock`` is advisory and local: it excludes runs on one machine (and on a network file system that
supports it, such as NFSv4 with lock support); two machines writing into one folder of a file system
without locking are not excluded.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType

from priorkit.errors import ConfigError, LockedError

__all__ = ["LOCK_NAME", "OutputLock"]

LOCK_NAME = ".priorkit.lock"


class OutputLock:
    """The exclusive lock of one output folder, held from :meth:`acquire` to :meth:`release`.

    Use as a context manager. ``what``: the command taking it, written into the lock file beside the
    pid, host and start time.
    """

    def __init__(self, out_dir: Path, what: str = "extract"):
        self.path = Path(out_dir) / LOCK_NAME
        self.what = what
        self._fd: int | None = None

    def acquire(self) -> "OutputLock":
        """Take the lock or fail at once.

        Raises:
            LockedError: another process holds it (the message names its pid, host and command).
            ConfigError: the folder cannot hold a lock file.
        """
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise ConfigError(f"cannot create the lock file {self.path} ({exc.strerror}); check --out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = _read_holder(fd)
            os.close(fd)
            raise LockedError(
                f"{self.path.parent} is in use by another priorkit run ({holder}); wait for it to finish or "
                "choose another --out"
            ) from None
        info = {"pid": os.getpid(), "host": socket.gethostname(), "command": self.what,
                "since_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(info) + "\n").encode(), 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Drop the lock (the file stays; the kernel would drop the lock at exit anyway)."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "OutputLock":
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.release()


def _read_holder(fd: int) -> str:
    """'pid N on host H (command, since T)' from a held lock file, as far as it can be read."""
    try:
        info = json.loads(os.pread(fd, 4096, 0).decode() or "{}")
    except (OSError, ValueError):
        info = {}
    if not info:
        return "holder unknown"
    return f"pid {info.get('pid', '?')} on host {info.get('host', '?')}, {info.get('command', '?')} since {info.get('since_utc', '?')}"
