"""The one atomic writer: whole files or none, with the mode a plain open() would give."""

from __future__ import annotations

import os

import pytest

from divergence.files import write_atomically, write_bytes_atomically


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_files_get_the_mode_of_a_plain_open(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        written = write_bytes_atomically(tmp_path / "sub" / "a.json", b"{}")
        with open(tmp_path / "plain", "w"):
            pass
    finally:
        os.umask(old)
    assert written.read_bytes() == b"{}"
    assert written.stat().st_mode & 0o777 == mode == (tmp_path / "plain").stat().st_mode & 0o777


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    path = write_bytes_atomically(tmp_path / "a.txt", b"old")

    def broken(tmp):
        tmp.write_bytes(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        write_atomically(path, broken)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt"]
