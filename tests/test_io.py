"""Outputs: only regular files are written, links are written through, the umask holds, nothing partial."""

import errno
import os
import stat
import time

import numpy as np
import pytest

from unigbp_bench import cli
from unigbp_bench import io as uio


def _device_or_fifo(path):
    """A character device (1, 3) like /dev/null where we may create one (root), else a FIFO."""
    try:
        os.mknod(path, 0o666 | stat.S_IFCHR, os.makedev(1, 3))
        return stat.S_ISCHR
    except (PermissionError, OSError):
        os.mkfifo(path)
        return stat.S_ISFIFO


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    return err


def test_solve_refuses_a_device_node_and_leaves_it_alone(tmp_path, capsys):
    node = tmp_path / "n"
    is_kind = _device_or_fifo(node)
    t0 = time.perf_counter()
    assert cli.main(["solve", "exp1", "--out", str(node)]) == 2
    assert time.perf_counter() - t0 < 5, "refused before the solve"
    assert "not a regular file" in _one_error_line(capsys)
    assert is_kind(os.lstat(node).st_mode), "the node is still what it was"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["n"], "no temporary file left"


def test_a_fifo_target_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    with pytest.raises(uio.OutputError, match="is a FIFO, not a regular file"):
        uio.atomic_write_text(fifo, "x")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_an_existing_folder_is_refused_on_one_line(tmp_path, capsys):
    (tmp_path / "d").mkdir()
    assert cli.main(["solve", "exp1", "--out", str(tmp_path / "d")]) == 2
    assert "is a folder" in _one_error_line(capsys)
    assert (tmp_path / "d").is_dir() and not list((tmp_path / "d").iterdir())


def test_a_symlink_is_written_through(tmp_path):
    target = tmp_path / "real.txt"
    target.write_text("old")
    target.chmod(0o640)
    link = tmp_path / "link.txt"
    link.symlink_to(target)
    uio.atomic_write_text(link, "new")
    assert link.is_symlink() and os.readlink(link) == str(target)
    assert target.read_text() == "new"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640, "a replaced file keeps its mode"


def test_a_symlink_to_a_device_is_refused(tmp_path):
    node = tmp_path / "n"
    is_kind = _device_or_fifo(node)
    link = tmp_path / "out.npz"
    link.symlink_to(node)
    with pytest.raises(uio.OutputError, match="a link to .*not a regular file"):
        uio.atomic_savez(link, x=np.zeros(3))
    assert is_kind(os.lstat(node).st_mode) and link.is_symlink()


@pytest.mark.parametrize("umask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_new_files_follow_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        path = uio.atomic_write_bytes(tmp_path / "a.bin", b"abc")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode and path.read_bytes() == b"abc"


def _disk_full(monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(uio.os, "fsync", full)


def test_disk_full_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    target = tmp_path / "r.txt"
    target.write_text("complete old result")
    _disk_full(monkeypatch)
    with pytest.raises(uio.OutputError, match="No space left on device"):
        uio.atomic_write_text(target, "new result")
    assert target.read_text() == "complete old result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.txt"]


def test_disk_full_in_solve_is_one_line_and_writes_nothing(tmp_path, monkeypatch, capsys):
    _disk_full(monkeypatch)
    out = tmp_path / "x.npz"
    assert cli.main(["solve", "exp1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot write") and "No space left on device" in err and err.count("\n") == 1
    assert not list(tmp_path.iterdir())


def test_printable_escapes_what_a_terminal_acts_on():
    assert uio.printable("a\x1b[2Jb\nc\rd\te\x7f\x9bf") == "a\\x1b[2Jb\\nc\\rd\\te\\x7f\\x9bf"
    assert uio.printable("plain ü → ok") == "plain ü → ok"
