"""What every ``python -m picawarp.X`` shares: one-line errors, argument checks, safe writes.

Bad input raises :class:`UserError`; :func:`main_wrapper` turns it into ``error: <message>`` on
stderr and exit code 2, with no traceback. Files are written atomically (temporary file, then
``os.replace``) so that an interrupted run never leaves a half-written checkpoint or image.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path


class UserError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


def main_wrapper(main):
    """Run ``main(argv)``; a UserError (or a file the user named that can't be read) exits 2."""

    def wrapped(argv=None):
        try:
            return main(argv)
        except UserError as e:
            print(f"error: {e}", file=sys.stderr)
            raise SystemExit(2) from None
        except KeyboardInterrupt:
            print("interrupted", file=sys.stderr)
            raise SystemExit(130) from None

    return wrapped


# ---- argparse types: each rejects a bad value with a message that names it -----------------

def _number(kind, name, ok, what):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a {name}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{text!r} must be {what}")
        return value

    parse.__name__ = name
    return parse


positive_int = _number(int, "integer", lambda v: v > 0, "a positive integer")
nonnegative_int = _number(int, "integer", lambda v: v >= 0, "zero or a positive integer")
positive_float = _number(float, "number", lambda v: v > 0, "positive")
nonnegative_float = _number(float, "number", lambda v: v >= 0, "zero or positive")
finite_float = _number(float, "number", lambda v: True, "finite")
unit_float = _number(float, "number", lambda v: 0 <= v <= 1, "between 0 and 1")


class ArgumentParser(argparse.ArgumentParser):
    """argparse with exit code 2 and a one-line message for bad arguments (argparse's own way)."""

    def error(self, message):
        self.print_usage(sys.stderr)
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)


class DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, except a default of None: there the help itself
    says what happens without the option ("default: the built-in scene")."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def formatter(prog):
    return DefaultsFormatter(prog, max_help_position=36, width=100)


# ---- safe writes ---------------------------------------------------------------------------

@contextmanager
def atomic_path(path):
    """Yield a temporary path beside ``path``; on success it replaces ``path`` in one step."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix + ".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def prepare_output_dir(path, overwrite: bool, what: str = "run") -> Path:
    """Create ``path``; an existing non-empty folder is refused unless ``overwrite``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"output {path} exists and is not a folder")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise UserError(f"output folder {path} already holds a {what}; choose another --out, "
                        f"or pass --overwrite (or --resume to continue it)")
    path.mkdir(parents=True, exist_ok=True)
    return path
