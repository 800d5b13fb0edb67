"""TensorBoard event files of a training run: one scalar per metric per epoch.

`pipeline train` and `pipeline clip train` write them under `<run folder>/tensorboard/`, so
`tensorboard --logdir workspace/runs` (or `workspace/clip`) shows every run's curves. The same
rows are in the run's metrics.parquet (and the `curves` results view); this is their copy for
the tool researchers open. torch.utils.tensorboard is imported only when a run writes.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterable
from pathlib import Path

TENSORBOARD_DIR = "tensorboard"
STEP = "epoch"


def write_epochs(folder: Path, rows: Iterable[dict]) -> None:
    """Add each row's numeric entries (booleans as 0/1) as scalars at step row['epoch']."""
    from torch.utils.tensorboard import SummaryWriter

    with contextlib.closing(SummaryWriter(log_dir=str(folder / TENSORBOARD_DIR))) as writer:
        for row in rows:
            step = int(row[STEP])
            for name, value in row.items():
                if name == STEP or not isinstance(value, (int, float)):
                    continue
                writer.add_scalar(name, float(value), step)
