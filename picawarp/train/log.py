"""A run's training log: RUN/log.csv (a row per logging window, appended as the run goes and
across --resume), RUN/curves.png (loss, training and validation PSNR against the step, drawn
from log.csv) and, with --tensorboard, the same values as TensorBoard scalars in
RUN/tensorboard/.

Columns of log.csv: stage, step, seconds (of training), loss and psnr (the window's mean
training loss and its PSNR), lr, rays_per_second, samples_per_second, occupied (the occupancy
grid's occupied share), cubeness_loss (the original method's L_n), val_psnr (the mean PSNR of
the first val views, rendered small, in rows where it was measured). Empty where not measured.
"""

from __future__ import annotations

import csv
from pathlib import Path

from picawarp import checks, files
from picawarp.data import images, plots

LOG = "log.csv"
CURVES = "curves.png"
TENSORBOARD = "tensorboard"
LOG_COLUMNS = ("stage", "step", "seconds", "loss", "psnr", "lr", "rays_per_second",
               "samples_per_second", "occupied", "cubeness_loss", "val_psnr")


def append_log(run: Path, row: dict) -> None:
    """One row of RUN/log.csv (the header first, in a new file), flushed: a log to plot or tail
    while the run goes on. Missing columns stay empty; a log begun with fewer columns (an
    older run, resumed) keeps its own."""
    path = Path(run) / LOG
    header = ""
    if path.exists() and path.stat().st_size:
        with open(path, encoding="utf-8") as f:
            header = f.readline().strip()
    columns = tuple(header.split(",")) if header else LOG_COLUMNS
    with open(path, "a", encoding="utf-8") as f:
        if not header:
            f.write(",".join(LOG_COLUMNS) + "\n")
        f.write(",".join(str(row.get(c, "")) for c in columns) + "\n")


def trim_log(run: Path, step: int) -> None:
    """Drop the rows of RUN/log.csv past ``step``, and a last row cut short: a run resumed from
    its checkpoint at that step logs those steps again (a killed run may have logged some after
    its last checkpoint)."""
    path = Path(run) / LOG
    if not path.exists():
        return
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    if not lines:
        return
    columns = lines[0].strip().split(",")
    if "step" not in columns:
        return
    column = columns.index("step")

    def keep(line):  # a whole row (a kill may have cut the last one short) up to ``step``
        row = line.rstrip("\n").split(",")
        return (line.endswith("\n") and len(row) == len(columns) and row[column].isdigit()
                and int(row[column]) <= step)

    kept = lines[:1] + [line for line in lines[1:] if keep(line)]
    if kept != lines:
        with files.atomic_path(path) as tmp:
            tmp.write_text("".join(kept), encoding="utf-8")


def read_log(run: Path) -> list[dict]:
    """The rows of RUN/log.csv as dicts of floats (None where empty); [] without a log."""
    path = Path(run) / LOG
    if not path.is_file():
        return []
    rows = []
    with open(path, encoding="utf-8", newline="") as f:
        for row in csv.DictReader(f):
            out = {}
            for k, v in row.items():
                try:
                    out[k] = float(v) if v not in (None, "") else None
                except ValueError:
                    out[k] = None
            rows.append(out)
    return rows


def curves_chart(rows: list[dict]):
    """The chart of a log's rows (:mod:`picawarp.data.plots`): the training loss (log scale),
    and the training batches' PSNR with the validation PSNR, against the step; a dashed line
    where stage 2 begins."""
    def column(name):
        pairs = [(r["step"], r[name]) for r in rows if r.get(name) is not None and r.get("step") is not None]
        return [p[0] for p in pairs], [p[1] for p in pairs]

    stage1 = [r["step"] for r in rows if r.get("stage") == 1 and r.get("step") is not None]
    stage2 = [r["step"] for r in rows if r.get("stage") == 2 and r.get("step") is not None]
    vlines = [max(stage1) if stage1 else min(stage2)] if stage2 else []
    loss = plots.Panel("training loss (MSE of the batch)", [plots.Series("loss", *column("loss"))],
                       log_y=True, vlines=vlines)
    psnr = plots.Panel("PSNR (dB)", [plots.Series("training batch", *column("psnr")),
                                     plots.Series("validation", *column("val_psnr"), dots=True)],
                       x_label="step", vlines=vlines)
    return plots.chart([loss, psnr])


def write_curves(run: Path) -> Path | None:
    """RUN/curves.png from RUN/log.csv; None (nothing written) without a log."""
    rows = read_log(run)
    if not rows:
        return None
    path = Path(run) / CURVES
    images.write_png(path, curves_chart(rows))
    return path


def check_tensorboard() -> None:
    """UserError unless TensorBoard's writer (torch.utils.tensorboard) imports."""
    import importlib

    try:
        importlib.import_module("torch.utils.tensorboard")
    except ImportError as e:
        raise checks.UserError(f"--tensorboard needs the tensorboard package, which does not "
                               f"import here ({e}): pip install tensorboard") from None


class RunLog:
    """Where a run's log rows go: RUN/log.csv, and RUN/tensorboard/ with ``tensorboard``."""

    SCALARS = ("loss", "psnr", "lr", "rays_per_second", "samples_per_second", "occupied",
               "cubeness_loss", "val_psnr")

    def __init__(self, run: Path, tensorboard: bool = False):
        self.run = Path(run)
        self.writer = None
        if tensorboard:
            check_tensorboard()
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run / TENSORBOARD))

    def append(self, row: dict) -> None:
        append_log(self.run, row)
        if self.writer is not None:
            for name in self.SCALARS:
                if row.get(name) not in (None, ""):
                    self.writer.add_scalar(name, float(row[name]), int(row["step"]))
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
