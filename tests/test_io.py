"""Atomic writes (vega_hf.utils.io): a finished write replaces the file (or folder) with the permissions a plain
``open()`` / ``mkdir`` would give; a failed one leaves the old file (or folder) and no temporary behind,
whichever entry point wrote it."""

import os
import stat

import pytest

from vega_hf.utils import io
from vega_hf.utils.io import atomic_dir, atomic_open, atomic_write_file, atomic_write_text


def _boom(*_):
    raise RuntimeError("writer failed")


@pytest.fixture
def umask_027():
    """A non-default umask, so the modes below come from the umask and not from a hard-coded 0644."""
    old = os.umask(0o027)
    yield
    os.umask(old)


def _private_writer(tmp):
    """A writer that, like safetensors 0.8's ``save_file``, writes a private temporary file and renames it."""
    fd = os.open(f"{tmp}.inner", os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, b"new")
    os.close(fd)
    os.replace(f"{tmp}.inner", tmp)


@pytest.mark.parametrize("write", [
    lambda path: atomic_write_text(path, "new"),
    lambda path: atomic_write_file(path, lambda tmp: open(tmp, "w").write("new")),
    lambda path: atomic_write_file(path, _private_writer),
])
def test_success_replaces_with_the_plain_open_mode(tmp_path, write, umask_027):
    path = tmp_path / "sub" / "f.txt"
    write(path)
    plain = tmp_path / "plain.txt"
    plain.write_text("x")
    assert path.read_text() == "new"
    assert stat.S_IMODE(os.stat(path).st_mode) == stat.S_IMODE(os.stat(plain).st_mode) == 0o640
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


def test_atomic_dir_creates_a_new_folder_with_plain_modes(tmp_path, umask_027):
    final = tmp_path / "parent" / "out"
    with atomic_dir(final) as tmp:
        assert tmp.is_dir() and tmp.parent == final.parent and tmp.name.startswith(".out.partial-")
        assert not final.exists()  # nothing at the destination while the block runs
        (tmp / "sub").mkdir(mode=0o700)
        (tmp / "sub" / "a.txt").write_text("a")
        _private_writer(tmp / "sub" / "weights.bin")
        (tmp / "run.sh").write_text("#!/bin/sh\n")
        os.chmod(tmp / "run.sh", 0o700)
    assert (final / "sub" / "a.txt").read_text() == "a"
    modes = {p.relative_to(final).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in [final, *final.rglob("*")]}
    # os.mkdir / open()'s modes under the umask, not mkdtemp's 0700 or a private writer's 0600; exec bits kept
    assert modes == {".": 0o750, "sub": 0o750, "sub/a.txt": 0o640, "sub/weights.bin": 0o640, "run.sh": 0o750}
    assert os.listdir(final.parent) == ["out"]


def test_atomic_dir_replaces_an_existing_folder(tmp_path):
    final = tmp_path / "out"
    final.mkdir()
    (final / "old.txt").write_text("old")
    with atomic_dir(final) as tmp:
        (tmp / "new.txt").write_text("new")
        assert (final / "old.txt").read_text() == "old"  # the old folder stays until the new one is done
    assert os.listdir(final) == ["new.txt"] and os.listdir(tmp_path) == ["out"]


def test_atomic_dir_failure_leaves_the_final_folder_untouched_and_no_temporary(tmp_path):
    final = tmp_path / "out"
    final.mkdir()
    (final / "old.txt").write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_dir(final) as tmp:
            (tmp / "half.txt").write_text("half")
            _boom()
    assert os.listdir(final) == ["old.txt"] and os.listdir(tmp_path) == ["out"]
    with pytest.raises(KeyboardInterrupt):  # any exception, not only Exception subclasses
        with atomic_dir(tmp_path / "new"):
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == ["out"]


def test_atomic_dir_puts_the_old_folder_back_when_the_swap_fails(tmp_path, monkeypatch):
    final = tmp_path / "out"
    final.mkdir()
    (final / "old.txt").write_text("old")
    real_replace, calls = os.replace, []

    def second_rename_fails(src, dst):
        calls.append((src, dst))
        if len(calls) == 2:  # the new folder onto `final`
            raise OSError("disk gone")
        return real_replace(src, dst)

    monkeypatch.setattr(io.os, "replace", second_rename_fails)
    with pytest.raises(OSError, match="disk gone"):
        with atomic_dir(final) as tmp:
            (tmp / "new.txt").write_text("new")
    assert os.listdir(final) == ["old.txt"] and os.listdir(tmp_path) == ["out"]
