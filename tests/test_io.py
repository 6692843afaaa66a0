"""Atomic writes (vega_hf.utils.io): a finished write replaces the file with ordinary permissions; a failed one
leaves the old file and no temporary behind, whichever of the three entry points wrote it."""

import os
import stat

import pytest

from vega_hf.utils.io import atomic_open, atomic_write_file, atomic_write_text


def _boom(*_):
    raise RuntimeError("writer failed")


@pytest.mark.parametrize("write", [
    lambda path: atomic_write_text(path, "new"),
    lambda path: atomic_write_file(path, lambda tmp: open(tmp, "w").write("new")),
])
def test_success_replaces_with_0644(tmp_path, write):
    path = tmp_path / "sub" / "f.txt"
    write(path)
    assert path.read_text() == "new" and stat.S_IMODE(os.stat(path).st_mode) == 0o644
    assert os.listdir(path.parent) == ["f.txt"]


def test_failure_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "f.txt"
    path.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_open(path, "w", encoding="utf-8") as f:
            f.write("half")
            _boom()
    with pytest.raises(RuntimeError):
        atomic_write_file(path, _boom)
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["f.txt"]
    with pytest.raises(ValueError, match="mode"):
        with atomic_open(path, "a"):
            pass
