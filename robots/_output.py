"""What PyBullet and its EGL plugin print at C level, kept off the terminal.

PyBullet prints its build time on stderr when it is imported, the EGL plugin its GL banner on
stdout when it is loaded, a line on stdout at every ``getCameraImage`` and another when the client
closes. None of it goes through ``sys.stdout``, so it is caught at the file descriptor: around
those calls, descriptors 1 and 2 are pointed at a log file (:func:`log_path`) with
``os.dup``/``os.dup2`` and put back afterwards. Nothing is lost: the log keeps it.

Verbose mode (:func:`set_verbose`, or the environment variable ``RIG_VERBOSE=1``, which worker
processes inherit) leaves the descriptors alone, so the chatter shows on the terminal again.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

_ENV_VERBOSE = "RIG_VERBOSE"
_ENV_LOG = "RIG_LOG"
_log_fd: int | None = None


def verbose() -> bool:
    """Whether C-level output goes to the terminal (``RIG_VERBOSE`` set to anything but 0)."""
    return os.environ.get(_ENV_VERBOSE, "") not in ("", "0")


def set_verbose(on: bool) -> None:
    """Turn verbose mode on or off, for this process and the processes it starts."""
    os.environ[_ENV_VERBOSE] = "1" if on else "0"


def log_path() -> Path:
    """Where the caught output goes: ``$RIG_LOG``, else ``<cache>/divergence-rig/pybullet.log``.

    The user cache is ``$XDG_CACHE_HOME``, else ``~/.cache``.
    """
    if os.environ.get(_ENV_LOG):
        return Path(os.environ[_ENV_LOG])
    cache = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(cache) / "divergence-rig" / "pybullet.log"


def _log_descriptor() -> int:
    global _log_fd
    if _log_fd is None:
        path = log_path()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            _log_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError:
            _log_fd = os.open(os.devnull, os.O_WRONLY)
    return _log_fd


@contextlib.contextmanager
def captured(*, stdout: bool = True, stderr: bool = True) -> Iterator[None]:
    """Inside the block, C-level writes to the chosen descriptors go to the log file."""
    if verbose() or not (stdout or stderr):
        yield
        return
    targets = [fd for fd, on in ((1, stdout), (2, stderr)) if on]
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    log = _log_descriptor()
    saved = []
    try:
        for fd in targets:
            saved.append((fd, os.dup(fd)))
            os.dup2(log, fd)
        yield
    finally:
        for fd, copy in saved:
            os.dup2(copy, fd)
            os.close(copy)
