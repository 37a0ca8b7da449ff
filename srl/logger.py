"""Metrics to CSV (train/eval/update), TensorBoard and, when enabled, wandb."""
from __future__ import annotations

import csv
import hashlib
import io
import sys
from pathlib import Path

from srl.atomic import atomic_write_text
from srl.config import WandbConfig


class CSVLog:
    """Append-only CSV, flushed per row; a row with new keys widens the header (earlier rows get blanks)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.fields: list[str] | None = None
        if path.exists() and path.stat().st_size > 0:
            with open(path, newline="") as f:
                self.fields = next(csv.reader(f), None)

    def rows(self) -> list[tuple[float, dict]]:
        """(frame, row) of every row; a last row that a crash cut short is dropped, any other bad one refused."""
        with open(self.path, newline="") as f:
            reader = csv.DictReader(f)
            if "frame" not in (reader.fieldnames or []):
                raise ValueError(f"{self.path} has no frame column: restore it, or move it away to start that log "
                                 f"afresh.")
            lines = [(reader.line_num, row) for row in reader]
        rows = []
        for i, (line, row) in enumerate(lines):
            try:  # a short row has None for its missing fields; a long one, its extra fields under the key None
                frame = float(row["frame"]) if None not in row and None not in row.values() else None
            except ValueError:
                frame = None
            if frame is not None:
                rows.append((frame, row))
            elif i < len(lines) - 1:
                raise ValueError(f"{self.path} line {line} is not a whole row of the log: restore the file, or "
                                 f"delete that line.")
            else:  # appends are the only writes: only the last row can be torn (e.g. zeros after a power cut)
                print(f"warning: {self.path} ends in a row cut short (line {line}); dropped.", file=sys.stderr)
        return rows

    def _rewrite(self, fields: list[str], last_frame: float = float("inf")) -> None:
        """Rewrite the file atomically under `fields`, keeping the rows logged at or before `last_frame`."""
        rows = [row for frame, row in self.rows() if int(frame) <= last_frame]
        text = io.StringIO(newline="")
        writer = csv.DictWriter(text, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(self.path, text.getvalue())
        self.fields = fields

    def truncate_after(self, frame: int) -> None:
        """Drop rows logged after `frame` (written after the checkpoint a resumed run continues from; -1: all)."""
        if frame < 0:  # the log starts afresh, unread: its first write may be what a crash tore
            self.path.unlink(missing_ok=True)
            self.fields = None
        elif self.fields is not None:
            self._rewrite(self.fields, frame)

    def write(self, row: dict) -> None:
        fresh = self.fields is None
        if fresh:
            self.fields = list(row)
        elif any(k not in self.fields for k in row):  # e.g. metrics that first appear after a skipped update
            self._rewrite(self.fields + [k for k in row if k not in self.fields])
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.fields)
            if fresh:
                writer.writeheader()
            writer.writerow(row)


def _wandb_id(run_dir: Path) -> str:
    """Stable across requeues of one run, distinct across sweeps whose job folders share a name."""
    digest = hashlib.sha1(str(run_dir.resolve()).encode()).hexdigest()[:8]
    return f"{run_dir.name}-{digest}"


class Logger:
    """train.csv (one row per episode), eval.csv (one per evaluation), update.csv (averaged update metrics),
    faults.csv (environment faults)."""

    def __init__(self, run_dir: Path, config: dict, wandb_cfg: WandbConfig, resume_frame: int) -> None:
        """Rows and events logged past resume_frame go; -1 (a fresh start, perhaps over a run killed before its first
        checkpoint) drops every CSV row and TensorBoard event already here."""
        from torch.utils.tensorboard import SummaryWriter

        self.csv = {kind: CSVLog(run_dir / f"{kind}.csv") for kind in ("train", "eval", "update", "faults")}
        for log in self.csv.values():
            log.truncate_after(resume_frame)
        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=resume_frame + 1)  # events at resume_frame stay
        self.wandb = None
        if wandb_cfg.mode != "disabled":
            import wandb

            task, aux = config["task"]["name"], config["aux"]["name"]
            self.wandb = wandb.init(project=wandb_cfg.project, entity=wandb_cfg.entity, mode=wandb_cfg.mode,
                                    group=wandb_cfg.group or f"{task}/{aux}", tags=[task, aux, f"seed{config['seed']}"],
                                    config=config, dir=str(run_dir), resume="allow", id=_wandb_id(run_dir))

    def log(self, kind: str, row: dict) -> None:
        self.csv[kind].write(row)
        frame = int(row["frame"])
        for key, value in row.items():
            if key not in ("frame", "step", "episode") and isinstance(value, (int, float)):
                self.tb.add_scalar(f"{kind}/{key}", value, frame)
        if self.wandb is not None:
            self.wandb.log({f"{kind}/{k}": v for k, v in row.items()}, step=frame)

    def close(self) -> None:
        self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
