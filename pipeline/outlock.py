"""One run per output folder: an advisory lock on `OUT/.eprecon.lock`.

Two `eprecon run` on the same `--out` would otherwise both finish and leave the folder
with files of both (one run's recording beside the other's summary). The lock is an
`fcntl.flock` on the lock file, which the kernel drops when the process ends however it
ends, so a killed run never blocks the next one; the file itself records who holds it
(pid, host, start time, command) so that a refusal can name the running process, and a
file left by a process that is gone says that the previous run did not end cleanly.

    with OutputLock(out) as lock:   # raises FolderBusy: one line naming folder and pid
        if lock.stale: print("warning:", lock.stale)
        ...

On a system without `fcntl` (Windows) the file is still written and read, and a live
holder is told by its pid alone.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".eprecon.lock"


class FolderBusy(RuntimeError):
    """Another live process holds the folder's lock."""


def _alive(pid: int) -> bool:
    """Whether a process with this pid exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    except OSError:
        return False
    return True


def _read_holder(path: Path) -> dict:
    try:
        holder = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _describe(holder: dict) -> str:
    pid = holder.get("pid", "?")
    host = holder.get("host")
    started = holder.get("started")
    where = f" on {host}" if host and host != socket.gethostname() else ""
    when = (f", started {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(started))}"
            if isinstance(started, (int, float)) else "")
    return f"pid {pid}{where}{when}"


class OutputLock:
    """The lock of one output folder (created if missing), held between `acquire` and
    `release` (or as a context manager).

    Attributes:
        folder: the output folder.
        stale: after `acquire`, a one-line note when the lock file was left by a process
            that is gone (its run did not end cleanly); None otherwise.
    """

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_NAME
        self.stale: str | None = None
        self._fd: int | None = None

    def acquire(self) -> OutputLock:
        """Take the lock.

        Raises:
            FolderBusy: a live process holds it (the message names the folder and it).
            OSError: the folder or the lock file cannot be written.
        """
        self.folder.mkdir(parents=True, exist_ok=True)
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            holder = _read_holder(self.path)
            if fcntl is None:
                break
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise FolderBusy(f"{self.folder}: another eprecon run is writing there "
                                 f"({_describe(holder)})") from None
            # The holder may have removed the file between our open and our flock: then
            # the lock is on a file nobody else will open, so open the new one.
            try:
                if os.fstat(fd).st_ino == os.stat(self.path).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        try:
            pid = holder.get("pid")
            same_host = holder.get("host", socket.gethostname()) == socket.gethostname()
            if isinstance(pid, int) and pid != os.getpid():
                if fcntl is None and same_host and _alive(pid):
                    raise FolderBusy(f"{self.folder}: another eprecon run is writing there "
                                     f"({_describe(holder)})")
                self.stale = (f"{self.folder}: took over the lock of a run that did not end "
                              f"cleanly ({_describe(holder)})")
            record = {"pid": os.getpid(), "host": socket.gethostname(),
                      "started": time.time(), "command": " ".join(sys.argv)}
            os.ftruncate(fd, 0)
            os.write(fd, (json.dumps(record) + "\n").encode())
            os.fsync(fd)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd
        return self

    def release(self) -> None:
        """Give the lock up and remove the lock file (a second call does nothing)."""
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        except OSError:
            pass
        os.close(self._fd)  # closing drops the flock
        self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
