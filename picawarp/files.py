"""Writing outputs safely: atomically (a temporary file, then ``os.replace``), so that an
interrupted run never leaves a half-written checkpoint or image, and never into a user's
existing run unless asked."""

from __future__ import annotations

import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from picawarp.checks import UserError


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one step."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # as open() would make it (mkstemp's is 0600)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def prepare_output_dir(path, overwrite: bool, what: str = "run") -> Path:
    """Create ``path``; an existing non-empty folder is refused unless ``overwrite``, and so is
    one this process cannot write into (checked before any work)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"output {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise UserError(f"output folder {path} already holds a {what}; choose another --out, "
                        f"or pass --overwrite (or --resume to continue it)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder {path}: {e.strerror or e}") from None
    check_writable(path / ".picawarp_write_test")
    return path


def check_writable(path) -> None:
    """UserError unless a file can be written at ``path`` (its folder created if need be): so
    that a command fails before its work, not after. Leaves nothing behind."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise UserError(f"cannot write {path}: {e.strerror or e}") from None
