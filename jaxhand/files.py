"""Writing files safely: every output appears complete or not at all.

`atomic_path` hands out a temporary name beside the target; the caller writes it, and only
when that succeeds is it flushed to disk (fsync) and renamed onto the target (an atomic replace
on POSIX), with the permissions an ordinary ``open()`` would have given (a replaced file keeps its own; a
symbolic link is written through, as by ``open()``: the file it points to is replaced). On any failure the temporary file is
removed and the target is left as it was.

The temporary file is created with ``os.open(..., O_CREAT | O_EXCL, 0o666)``, so the kernel
applies the process umask itself: nothing here reads or changes the umask, and threads may
write files concurrently (the pose editor writes exports from worker threads).
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path

_ATTEMPTS = 100  # name collisions are astronomically unlikely; this only bounds the loop


def _create_temporary(folder: Path, prefix: str, suffix: str) -> str:
    """Create a new empty file in `folder` (mode 0o666 less the umask) and return its name."""
    flags = os.O_CREAT | os.O_EXCL | os.O_WRONLY | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOFOLLOW", 0)
    for _ in range(_ATTEMPTS):
        name = os.path.join(folder, f"{prefix}{secrets.token_hex(6)}{suffix}")
        try:
            fd = os.open(name, flags, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return name
    raise FileExistsError(f"could not create a temporary file in {str(folder)!r} after {_ATTEMPTS} attempts")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[str]:
    """A temporary file name in `path`'s folder, renamed onto `path` when the block succeeds.

    **Arguments:**

    - `path`: the target file; its folder must exist (callers decide whether to create it). A
      symbolic link is written through, as ``open()`` writes: the file it points to is replaced
      (its temporary beside it, in its folder) and the link is kept.
    - `suffix`: the temporary name's extension (default: `path`'s own), for writers that pick
      their format from the file name.

    **Returns** (as the context value): the temporary file's name; the file exists and is empty,
    with the permissions ``open(path, "w")`` would give (0o666 less the umask; an existing
    file's own, which it keeps when replaced).

    **Raises:** `PermissionError` naming `path` when the folder cannot be written; whatever the
    block raises (the temporary file is removed first).
    """
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    if path.is_symlink():  # replacing the link itself would turn it into a regular file
        path = Path(os.path.realpath(path))
    try:
        tmp = _create_temporary(path.parent, f".{path.name}.", f".tmp{suffix}")
    except OSError as err:
        raise PermissionError(f"cannot write {str(path)!r}: {err}") from err
    try:
        yield tmp
        _fsync(tmp)  # the data on disk before the name: else a crash can leave an empty file under it
        with contextlib.suppress(FileNotFoundError):  # a file replaced keeps its mode, as open() keeps it
            os.chmod(tmp, stat.S_IMODE(os.stat(path).st_mode))
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # and the rename itself (a folder cannot be opened everywhere)
        _fsync(path.parent, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))


def _fsync(name: str | os.PathLike, flags: int = os.O_RDWR if os.name == "nt" else os.O_RDONLY) -> None:
    # (Windows flushes only a handle open for writing; before the chmod, which may make it read-only)
    fd = os.open(name, flags | getattr(os, "O_CLOEXEC", 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
