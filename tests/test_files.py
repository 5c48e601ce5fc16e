"""Atomic writes (`jaxhand.files.atomic_path`): permissions from the umask, never touched, and
safe from many threads at once."""

import os
import stat
import threading

import pytest

from jaxhand.files import atomic_path


def _write(path, data: bytes):
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


@pytest.mark.parametrize("mask", [0o022, 0o077, 0o002])
def test_permissions_follow_the_umask(tmp_path, mask):
    old = os.umask(mask)
    try:
        _write(tmp_path / "out.bin", b"x")
        with open(tmp_path / "plain.bin", "wb") as fh:  # what an ordinary open() gives
            fh.write(b"x")
    finally:
        os.umask(old)
    got = stat.S_IMODE(os.stat(tmp_path / "out.bin").st_mode)
    assert got == 0o666 & ~mask == stat.S_IMODE(os.stat(tmp_path / "plain.bin").st_mode)


def test_a_replaced_file_keeps_its_permissions(tmp_path):
    """A private file (0o600) came back 0o644 when overwritten (the new file took the umask's
    mode; an ordinary open() keeps the existing file's)."""
    old = os.umask(0o022)
    try:
        for name in ("out.bin", "plain.bin"):
            (tmp_path / name).write_bytes(b"old")
            os.chmod(tmp_path / name, 0o600)
        _write(tmp_path / "out.bin", b"new")
        with open(tmp_path / "plain.bin", "wb") as fh:
            fh.write(b"new")
    finally:
        os.umask(old)
    assert (tmp_path / "out.bin").read_bytes() == b"new"
    got = stat.S_IMODE(os.stat(tmp_path / "out.bin").st_mode)
    assert got == 0o600 == stat.S_IMODE(os.stat(tmp_path / "plain.bin").st_mode)


def test_the_umask_is_never_changed(tmp_path, monkeypatch):
    calls = []
    real = os.umask
    monkeypatch.setattr(os, "umask", lambda m: calls.append(m) or real(m))
    _write(tmp_path / "a.bin", b"a")
    assert calls == []


def test_failure_leaves_the_target_and_no_temporary(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_text("good")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp, open(tmp, "w") as fh:
            fh.write("half")
            raise RuntimeError("boom")
    assert target.read_text() == "good"
    assert sorted(os.listdir(tmp_path)) == ["keep.txt"]


def test_unwritable_folder_names_the_target(tmp_path):
    with pytest.raises(PermissionError, match="cannot write .*nowhere"):
        with atomic_path(tmp_path / "missing" / "nowhere.txt"):
            pass


def test_concurrent_writers(tmp_path):
    """Many threads writing many files (and the same file) at once, while another thread
    creates files with plain open(): every file complete, every mode 0o666 & ~umask."""
    mask = os.umask(0o022)
    os.umask(mask)
    errors = []
    barrier = threading.Barrier(9)

    def writer(k):
        try:
            barrier.wait()
            for i in range(40):
                _write(tmp_path / f"f{k}_{i}.bin", bytes([k]) * 1000)
                _write(tmp_path / "shared.bin", bytes([k]) * 1000)
        except Exception as err:  # pragma: no cover - reported below
            errors.append(err)

    def plain():
        barrier.wait()
        for i in range(200):
            with open(tmp_path / f"plain{i}.bin", "wb") as fh:
                fh.write(b"p")

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(8)] + [threading.Thread(target=plain)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    names = os.listdir(tmp_path)
    assert not [n for n in names if ".tmp" in n]
    for n in names:
        mode = stat.S_IMODE(os.stat(tmp_path / n).st_mode)
        assert mode == 0o666 & ~mask, (n, oct(mode))
    data = (tmp_path / "shared.bin").read_bytes()
    assert len(data) == 1000 and len(set(data)) == 1  # one writer's whole file, never a mix
    for k in range(8):
        assert (tmp_path / f"f{k}_39.bin").read_bytes() == bytes([k]) * 1000


def test_the_data_reaches_the_disk_before_the_name(tmp_path, monkeypatch):
    """The temporary file was renamed onto the target unsynced: after a crash the target could
    be empty (the rename on disk, the data not yet), which is neither the old file nor the new."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: events.append(("fsync", os.fstat(fd).st_ino)) or real_fsync(fd))
    monkeypatch.setattr(os, "replace", lambda a, b: events.append(("replace", os.stat(a).st_ino)) or real_replace(a, b))
    _write(tmp_path / "out.bin", b"data")
    (_, synced), (_, renamed) = events[:2]
    assert events[0][0] == "fsync" and events[1][0] == "replace" and synced == renamed
    assert events[2:] == [("fsync", os.stat(tmp_path).st_ino)]  # then the folder, which holds the new name
    assert (tmp_path / "out.bin").read_bytes() == b"data"


def test_a_symbolic_link_is_written_through(tmp_path):
    """A link at the target was replaced by a regular file (the rename put the new file over the
    link): an ordinary open() writes the file it points to and keeps the link, as now."""
    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "image.data"
    target.write_bytes(b"old")
    os.chmod(target, 0o600)
    link = tmp_path / "out.png"
    link.symlink_to(os.path.join("real", "image.data"))
    suffixes = []
    with atomic_path(link) as tmp, open(tmp, "wb") as fh:
        suffixes.append(os.path.basename(tmp))
        assert os.path.dirname(tmp) == str(target.parent)  # the rename stays within the target's folder
        fh.write(b"new")
    assert link.is_symlink() and os.readlink(link) == os.path.join("real", "image.data")
    assert target.read_bytes() == b"new" and stat.S_IMODE(os.stat(target).st_mode) == 0o600
    assert suffixes[0].endswith(".png")  # writers still see the name the caller gave
    assert sorted(os.listdir(tmp_path / "real")) == ["image.data"]
    dangling = tmp_path / "later.txt"  # a link to a file not yet there: open() creates it
    dangling.symlink_to(tmp_path / "real" / "new.txt")
    _write(dangling, b"made")
    assert dangling.is_symlink() and (tmp_path / "real" / "new.txt").read_bytes() == b"made"
