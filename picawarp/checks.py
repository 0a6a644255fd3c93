"""Bad input from the user, and the checks of values a user gives (command-line numbers).

Bad input raises :class:`UserError`; the commands (``picawarp.cli``) report it as one line,
``error: <message>``, with exit code 2 and no traceback.
"""

from __future__ import annotations

import argparse
import math
import numbers


class UserError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


class TrainingError(Exception):
    """A run that cannot go on (its loss became non-finite, its field empty for good): reported
    in one line, exit code 1."""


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
seed_int = _number(int, "integer", lambda v: -2**63 <= v < 2**63, "a 64-bit integer")


def check_box(values, what: str) -> tuple[tuple, tuple]:
    """(lo, hi) of a box given as 6 numbers lo_x lo_y lo_z hi_x hi_y hi_z; UserError, naming
    ``what`` (``--box``, ``--pin ...``), unless each is finite and lo < hi."""
    try:
        flat = [float(v) for v in values]
    except (TypeError, ValueError):
        flat = []
    if len(flat) != 6 or not all(math.isfinite(v) for v in flat) \
            or any(a >= b for a, b in zip(flat[:3], flat[3:])):
        shown = " ".join(f"{v:g}" for v in flat) if flat else repr(values)
        raise UserError(f"{what} {shown}: a box is 6 finite numbers lo_x lo_y lo_z hi_x hi_y hi_z, "
                        "each lo below its hi")
    return tuple(flat[:3]), tuple(flat[3:])


def check_region(values, what: str = "--lambda-region") -> None:
    """UserError unless ``values`` are a box's 6 numbers (:func:`check_box`) and a lambda >= 0."""
    values = list(values)
    if len(values) != 7:
        raise UserError(f"{what} {values}: 6 box numbers and a lambda")
    check_box(values[:6], what)
    if not values[6] >= 0:
        raise UserError(f"{what} ... {values[6]:g}: lambda must be >= 0")


def yes_no(text: str) -> bool:
    """argparse type of a yes/no option: 1/true/yes/on or 0/false/no/off."""
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{text!r} is not yes or no")


def memory_bytes() -> int:
    """This machine's physical memory in bytes (0 where the system does not say)."""
    import os

    try:
        return int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return 0


MEMORY_SHARE = 0.75  # the most of the machine's memory one array's estimate may take


# Liu & Jacobson's lambda: 0.2 their default, 1-2 strong; far past 1000 the L1 term alone decides
# the rotations and the energy leaves float range (lambda 1e30 never converged)
MAX_LAMBDA = 1000.0


def check_lambda(value, what: str = "--lambda") -> None:
    """UserError unless the cubeness strength ``value`` is a number from 0 to MAX_LAMBDA."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or not 0 <= value <= MAX_LAMBDA:
        raise UserError(f"{what} {value!r}: the cubeness strength must be a number from 0 to "
                        f"{MAX_LAMBDA:g}")


MAX_IMAGE_SIDE = 16384  # pixels: the widest or tallest image picawarp renders
MAX_FRAMES = 100_000  # frames of one video (an hour at 30 fps)
RENDER_BYTES_PER_PIXEL = 64  # a rendered image's colour, opacity, depth, rays and 8-bit frame


def check_image_size(height, width, option: str) -> None:
    """UserError, before any work, for an image to render that is not 1 to
    :data:`MAX_IMAGE_SIDE` pixels a side or would not fit in memory; ``option`` names what sets
    it (``--res``, ``--render-size``, a camera path's ``render_width``)."""
    for side in (height, width):
        if isinstance(side, bool) or not isinstance(side, numbers.Integral) \
                or not 1 <= side <= MAX_IMAGE_SIDE:
            raise UserError(f"{option}: an image of {width}x{height} pixels; each side must be a "
                            f"whole number from 1 to {MAX_IMAGE_SIDE}")
    check_memory(float(height) * width * RENDER_BYTES_PER_PIXEL, f"a {width}x{height} render",
                 option)


def check_frames(n, option: str) -> None:
    """UserError for a video of other than 1 to :data:`MAX_FRAMES` frames."""
    if isinstance(n, bool) or not isinstance(n, numbers.Integral) or not 1 <= n <= MAX_FRAMES:
        raise UserError(f"{option} {n}: a video takes 1 to {MAX_FRAMES:,} frames")


def check_memory(needed: float, what: str, option: str, change: str = "lower") -> None:
    """UserError, before any allocation, when ``what`` would need more than
    :data:`MEMORY_SHARE` of the machine's memory: says how much and which option to
    ``change`` ("lower --res", "raise --downscale")."""
    total = memory_bytes()
    if total and needed > MEMORY_SHARE * total:
        raise UserError(f"{what} would need about {needed / 2**30:,.1f} GiB, more than this "
                        f"machine's {total / 2**30:,.1f} GiB of memory allows: {change} {option}")
