"""Training metrics: one JSON object per line in ``metrics.jsonl``, mirrored to TensorBoard if installed.

A resumed run first drops every line past the step it resumes from (and any line a kill cut short), so
the file always reads as one uninterrupted run.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from .io import atomic_write_text

METRICS_NAME = "metrics.jsonl"


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """The records of a ``metrics.jsonl`` (a run dir or the file itself); a torn last line is skipped."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_NAME
    if not path.is_file():
        return []
    records = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict):
            records.append(record)
    return records


class MetricsLogger:
    """Appends records to ``run_dir/metrics.jsonl`` and, if possible, TensorBoard events to ``run_dir/tb``."""

    def __init__(self, run_dir: str | Path, start_step: int = 0, tensorboard: bool = True):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / METRICS_NAME
        if start_step > 0:
            kept = [r for r in read_metrics(self.path) if int(r.get("step", 0)) <= start_step]
            atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        elif self.path.exists():
            self.path.unlink()
        self._file = open(self.path, "a", encoding="utf-8")  # noqa: SIM115 - kept open for the run
        self._tb: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is an optional extra
                SummaryWriter = None  # type: ignore[assignment,misc]
            if SummaryWriter is not None:
                # purge_step hides events a killed run wrote after its last checkpoint.
                self._tb = SummaryWriter(str(self.run_dir / "tb"), purge_step=start_step or None)

    @property
    def tensorboard(self) -> bool:
        return self._tb is not None

    def log(self, step: int, values: dict[str, Any]) -> None:
        record = {"step": step, **values}
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()
        if self._tb is not None:
            for key, value in values.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                    self._tb.add_scalar(key, value, step)

    def close(self) -> None:
        self._file.close()
        if self._tb is not None:
            self._tb.close()
            self._tb = None


__all__ = ["METRICS_NAME", "MetricsLogger", "read_metrics"]
