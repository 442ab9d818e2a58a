"""The one atomic writer of the project: every output file (MCAP logs, summaries, noise files,
calibrations, campaign rows, layouts) goes through ``atomic_output``.

The file is written to ``<target folder>/.<name>.<random>.partial`` (``tempfile.NamedTemporaryFile(
dir=target folder, delete=False)``), flushed, fsynced, given the permissions of the file it replaces
(0o644 for a new one) and then ``os.replace``d onto the target, and the folder is fsynced: a reader sees
the old file or the new one, never half of one, and a crash or Ctrl-C leaves at most the ``.partial``
file. On any exception the temporary file is removed and an existing target is left untouched.
"""
from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager

from fusion.errors import ConfigError

NEW_FILE_MODE = 0o644


@contextmanager
def atomic_output(path, what: str = "output", error: type = ConfigError):
    """Yield a binary file object in the target's folder; on success it replaces ``path``. ``what`` names
    the file in the messages; a missing folder or a directory at ``path`` raises ``error`` (a
    ``FusionError``: ``LogError`` for the MCAP writer, ``ConfigError`` for the rest)."""
    name = os.fspath(path)
    target = os.path.abspath(name)
    folder = os.path.dirname(target)
    if not os.path.isdir(folder):
        raise error(f"{what} {name}: expected an existing output folder, got none at {folder}")
    if os.path.isdir(target):
        raise error(f"{what} {name}: expected a file path, got a directory")
    mode = (os.stat(target).st_mode & 0o777) if os.path.exists(target) else NEW_FILE_MODE
    tmp = tempfile.NamedTemporaryFile(dir=folder, delete=False, suffix=".partial",
                                      prefix="." + os.path.basename(target) + ".")
    try:
        yield tmp.file
        tmp.flush()
        os.fsync(tmp.fileno())
        tmp.close()
        os.chmod(tmp.name, mode)
        os.replace(tmp.name, target)
    except BaseException:
        tmp.close()
        try:
            os.unlink(tmp.name)
        except FileNotFoundError:
            pass
        raise
    _fsync_folder(folder)


def atomic_write_text(path, text: str, what: str = "output") -> None:
    """``text`` (UTF-8) written to ``path`` through ``atomic_output``."""
    with atomic_output(path, what) as fh:
        fh.write(text.encode("utf-8"))


def _fsync_folder(folder: str) -> None:
    """Make the rename itself durable (POSIX: the folder entry is only on disk once the folder is synced)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
