"""Writing outputs safely: atomically (a temporary file, then ``os.replace``), so that an
interrupted run never leaves a half-written checkpoint or image, and never into a user's
existing run unless asked."""

from __future__ import annotations

import os
import shutil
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


TEMPORARY = ".*.tmp"  # what an interrupted atomic_path leaves (a kill -9 between its steps)


def prepare_output_dir(path, overwrite: bool, what: str = "run", owned=(TEMPORARY,)) -> Path:
    """Create ``path``; an existing non-empty folder is refused unless ``overwrite``, and so is
    one this process cannot write into (checked before any work). ``overwrite`` makes it a
    fresh folder of its kind: the entries matching the ``owned`` glob patterns (what the
    command writes there, files or folders) are removed first, so that nothing of the old
    output can be taken for the new; anything else in the folder (a user's own file) stays."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"output {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise UserError(f"output folder {path} already holds a {what}; choose another --out, "
                        f"or pass --overwrite (or --resume to continue it)")
    if path.is_dir() and overwrite:
        remove_owned(path, owned)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the output folder {path}: {e.strerror or e}") from None
    check_writable(path / ".picawarp_write_test")
    return path


def remove_owned(folder: Path, owned) -> None:
    """Remove the entries of ``folder`` that match any of the glob patterns ``owned``."""
    for pattern in owned:
        for entry in Path(folder).glob(pattern):
            try:
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry)
                else:
                    entry.unlink()
            except OSError as e:
                raise UserError(f"cannot remove the old {entry}: {e.strerror or e}") from None


@contextmanager
def removed_on_failure(folder, owned):
    """Where the enclosed code fails (an error, Ctrl-C), what it wrote of ``owned`` (glob
    patterns) in ``folder`` is removed, and the folder too if nothing else is left in it: a
    failed command leaves no partial output behind."""
    try:
        yield
    except BaseException:
        try:
            remove_owned(folder, owned)
        except UserError:
            pass
        remove_if_empty(folder)
        raise


def remove_if_empty(folder) -> None:
    """Remove ``folder`` if it holds nothing (a command that failed before writing anything)."""
    try:
        Path(folder).rmdir()
    except OSError:
        pass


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
