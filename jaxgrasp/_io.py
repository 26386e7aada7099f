"""Atomic file output: write a temporary file beside the target, then rename it over."""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile


@contextlib.contextmanager
def atomic_path(path, mode: int | None = None):
    """Yield a temporary path in the folder of ``path``; on success it replaces ``path``
    (``os.replace``: readers see the old file or the whole new one, never a part). On an
    error the temporary file is removed and ``path`` is untouched.

    Args:
      path: the file to write.
      mode: its permissions (e.g. ``0o600``); default: those a new file gets under the umask.
        The temporary file is private to the user (``tempfile.mkstemp``) until it is renamed.
    """
    path = pathlib.Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=path.suffix)
    os.close(fd)
    try:
        yield pathlib.Path(tmp)
        if mode is None:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
