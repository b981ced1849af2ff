"""Writing files so that nothing is ever half-written: the project's one atomic writer.

:func:`write_atomically` writes into a new temporary file beside the target and renames it over
the target (``os.replace``, atomic on POSIX): a reader sees the old file or the whole new one,
and a write that fails leaves the old file as it was and no temporary behind. The temporary
file is created with mode 0666 minus the process's umask, as a plain ``open(path, "w")`` would
create the target (0644 under umask 022), so a shared results folder stays readable.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Callable
from pathlib import Path

__all__ = ["write_atomically", "write_bytes_atomically"]


def write_atomically(path: Path | str, write: Callable[[Path], object]) -> Path:
    """Call ``write(temporary_path)`` to fill a new file, then rename it to ``path``.

    The parent folder is created if missing. Returns ``path``. Whatever ``write`` raises
    propagates, with the temporary file removed and ``path`` untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)  # the umask applies
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_bytes_atomically(path: Path | str, data: bytes) -> Path:
    """:func:`write_atomically` of ``data``."""
    return write_atomically(path, lambda tmp: tmp.write_bytes(data))
