"""Progress of long work, on a terminal and in a log file alike.

On a terminal: tqdm's live bar. Anywhere else (``nohup``, ``> log``, SLURM, CI, a notebook's
captured stderr) tqdm's ``disable=None`` would show nothing at all; there each bar is a plain
line instead, written every :data:`LOG_EVERY` seconds and at the end, so a log says how far a
run has come.
"""

from __future__ import annotations

import sys

from tqdm import tqdm

LOG_EVERY = 10.0  # seconds between two progress lines in a log


def bar(iterable=None, *, total=None, desc: str = None, unit: str = "it", enabled: bool = True,
        leave: bool = True, initial: int = 0) -> tqdm:
    """A progress bar over ``iterable`` or to ``total`` on stderr (see the module docstring);
    ``enabled`` False: none."""
    if not enabled:
        return tqdm(iterable, total=total, disable=True)
    if sys.stderr.isatty():
        return tqdm(iterable, total=total, desc=desc, unit=unit, dynamic_ncols=True, leave=leave,
                    initial=initial, file=sys.stderr)
    # (tqdm's set_description appends ": " to a description; the one given here gets it too)
    return tqdm(iterable, total=total, desc=f"{desc}: " if desc else None, unit=unit, leave=True, initial=initial,
                file=sys.stderr, mininterval=LOG_EVERY, maxinterval=LOG_EVERY, ascii=True,
                bar_format="{desc}{n_fmt}/{total_fmt} {unit} ({percentage:.0f}%), "
                           "{elapsed} elapsed, {remaining} left{postfix}\n")
