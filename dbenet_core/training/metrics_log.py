"""Training metrics on disk: one CSV row per step, a JSON summary and a PNG of the curves."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

STEP_FIELDS = ["step", "epoch", "loss", "positive", "negative", "distillation", "lr", "seconds"]
VALIDATION_FIELDS = ["step", "fmr", "inlier_ratio", "pairs"]


class MetricsLog:
    """Append-only step / validation records under ``out`` (``metrics.csv``, ``validation.csv``,
    ``metrics.json``, ``curves.png``); reopening after a resume drops rows past the resumed step."""

    def __init__(self, out: Path, resume_step: int = 0):
        self.out = Path(out)
        self.steps = self._read(self.out / "metrics.csv", resume_step)
        self.validations = self._read(self.out / "validation.csv", resume_step)

    @staticmethod
    def _read(path: Path, resume_step: int) -> list[dict[str, float]]:
        if resume_step == 0 or not path.is_file():
            return []
        with path.open(newline="") as handle:
            rows = [{key: float(value) for key, value in row.items()} for row in csv.DictReader(handle)]
        return [row for row in rows if row["step"] <= resume_step]

    def add_step(self, row: dict[str, float]) -> None:
        self.steps.append({key: float(row[key]) for key in STEP_FIELDS})

    def add_validation(self, row: dict[str, float]) -> None:
        self.validations.append({key: float(row[key]) for key in VALIDATION_FIELDS})

    @staticmethod
    def _write_csv(path: Path, fields: list[str], rows: list[dict[str, float]]) -> None:
        with path.open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)

    def write(self, summary: dict[str, Any]) -> None:
        """Rewrite the CSV files, ``metrics.json`` (summary + all rows) and ``curves.png``."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._write_csv(self.out / "metrics.csv", STEP_FIELDS, self.steps)
        self._write_csv(self.out / "validation.csv", VALIDATION_FIELDS, self.validations)
        document = {"summary": summary, "steps": self.steps, "validation": self.validations}
        (self.out / "metrics.json").write_text(json.dumps(document, indent=1))
        self._plot(self.out / "curves.png")

    def _plot(self, path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        figure, (loss_axis, fmr_axis) = plt.subplots(1, 2, figsize=(10, 4))
        if self.steps:
            steps = [row["step"] for row in self.steps]
            for key in ("loss", "positive", "negative"):
                loss_axis.plot(steps, [row[key] for row in self.steps], label=key, linewidth=0.8)
            loss_axis.legend()
        loss_axis.set_xlabel("step")
        loss_axis.set_title("training loss")
        if self.validations:
            fmr_axis.plot([row["step"] for row in self.validations], [row["fmr"] for row in self.validations], "o-",
                          label="FMR")
            fmr_axis.plot([row["step"] for row in self.validations],
                          [row["inlier_ratio"] for row in self.validations], "s--", label="inlier ratio")
            fmr_axis.legend()
        fmr_axis.set_ylim(0.0, 1.0)
        fmr_axis.set_xlabel("step")
        fmr_axis.set_title("validation")
        figure.tight_layout()
        figure.savefig(path, dpi=90)
        plt.close(figure)
