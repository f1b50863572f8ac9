"""What a run writes while it trains: metrics.jsonl, TensorBoard events, a loss-curve figure.

TensorBoard events are written with tensorboardX (the same event format as clu's
`metric_writers.SummaryWriter`, whose package imports TensorFlow; tensorboardX does not).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class MetricsLog:
    """One JSON object per logged step in `path` (step, stage, loss, ...), plus TensorBoard.

    A file can hold several stages (flow, drn). Resuming stage S from step n drops S's lines
    logged after n (they were written after the last checkpoint and will be logged again), so
    the file reads as one uninterrupted run."""

    def __init__(self, path: Path, tensorboard_dir: Path | None = None, stage: str = "train",
                 resume_step: int = 0, enabled: bool = True):
        self.path, self.enabled, self.stage = Path(path), enabled, stage
        self.writer = None
        if not enabled:
            return
        kept = [r for r in read_metrics(self.path) if r.get("stage") != stage or r["step"] <= resume_step]
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_text("".join(json.dumps(r) + "\n" for r in kept))
        if tensorboard_dir is not None:
            from tensorboardX import SummaryWriter

            purge = resume_step + 1 if resume_step else None  # drop events logged after the checkpoint
            self.writer = SummaryWriter(str(tensorboard_dir), purge_step=purge)

    def write(self, step: int, scalars: dict[str, float]) -> None:
        if not self.enabled:
            return
        record = {"step": int(step), "stage": self.stage, **{k: float(v) for k, v in scalars.items()}}
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
        if self.writer is not None:
            for k, v in scalars.items():
                self.writer.add_scalar(k, float(v), int(step))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def read_metrics(path: Path) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def loss_curve(records: list[dict], path: Path, title: str = "training loss") -> Path:
    """PNG of the loss against the step (raw and a running mean)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.asarray([r["step"] for r in records])
    loss = np.asarray([r["loss"] for r in records])
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(steps, loss, lw=0.6, alpha=0.5, label="loss")
    if len(loss) >= 10:
        w = max(len(loss) // 20, 5)
        smooth = np.convolve(loss, np.ones(w) / w, mode="valid")
        ax.plot(steps[w - 1:], smooth, lw=1.5, label=f"mean of {w}")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)
