"""Writing files safely: every output appears complete or not at all.

`atomic_path` hands out a temporary name beside the target; the caller writes it, and only
when that succeeds is it renamed onto the target (an atomic replace on POSIX), with the
permissions an ordinary ``open()`` would have given. On any failure the temporary file is
removed and the target is left as it was.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def _default_mode() -> int:
    # mkstemp creates 0600 files; give outputs the permissions an ordinary open() would.
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[str]:
    """A temporary file name in `path`'s folder, renamed onto `path` when the block succeeds.

    **Arguments:**

    - `path`: the target file; its folder must exist (callers decide whether to create it).
    - `suffix`: the temporary name's extension (default: `path`'s own), for writers that pick
      their format from the file name.

    **Raises:** `PermissionError` naming `path` when the folder cannot be written; whatever the
    block raises (the temporary file is removed first).
    """
    path = Path(path)
    suffix = path.suffix if suffix is None else suffix
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{suffix}")
    except OSError as err:
        raise PermissionError(f"cannot write {str(path)!r}: {err}") from err
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _default_mode())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
