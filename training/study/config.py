"""What a study runs: its inputs, seeds, preset, the P1 sweep and the training overrides.

Torch-free, so the CLI can check options and show defaults without loading a model library.
The `demo` preset is 3 seeds that train to convergence (early stopping on the validation loss
with a patience) on the demo data; `paper` is 5 seeds with the paper's epochs, for a GPU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from pipeline.core.errors import UsageError
from training.dcg.config import SETTINGS as DCG_SETTINGS
from training.drive.config import SETTINGS as DRIVE_SETTINGS
from training.settings import read_settings

KIND = "study"
SCHEMA_VERSION = 1
SUMMARY_FILE = "summary.parquet"
DEFAULT_SWEEP = tuple(round(0.02 * i, 2) for i in range(16))  # sigma 0, 0.02, ..., 0.30
DEFAULT_MIN_TEST_ROUTES = 8
TEST_SPLIT = "test"
# Table 2's DRIVE loss subsets (--ablation): each a DRIVE run from the seed's DCG.
ABLATION_LOSSES = ("", "ci,si", "co,so")


@dataclass(frozen=True)
class StudyPreset:
    """Seeds and the training settings a preset gives (DCG's and DRIVE's by field name)."""

    seeds: int
    train_preset: str
    dcg: dict[str, Any]
    drive: dict[str, Any]


PRESETS = {
    # Converged DCG on the demo data: many epochs, stopped once validation stops improving.
    "demo": StudyPreset(3, "demo", {"epochs": 600, "patience": 40}, {"patience": 10}),
    "paper": StudyPreset(5, "paper", {"patience": 20}, {"patience": 10}),
}


@dataclass(frozen=True)
class StudyConfig:
    """One study: inputs, seeds 0..seeds-1 on each of split_seeds route splits (0 the dataset
    as given, 1.. its re-splits), preset, ablation, the P1 sweep and overrides."""

    dataset: str | None = None
    embeddings: str | None = None
    concepts: str = "base"
    seeds: int | None = None
    preset: str = "demo"
    ablation: bool = False
    split_seeds: int = 1
    workers: int = 1
    min_test_routes: int = DEFAULT_MIN_TEST_ROUTES
    sweep: tuple[float, ...] = DEFAULT_SWEEP
    dcg: dict[str, Any] = field(default_factory=dict)
    drive: dict[str, Any] = field(default_factory=dict)

    def validate(self) -> StudyConfig:
        """Every option in range (a one-line UsageError naming it); seeds filled from the preset."""
        if self.preset not in PRESETS:
            raise UsageError(f"--preset must be one of {', '.join(PRESETS)}, not {self.preset!r}")
        seeds = PRESETS[self.preset].seeds if self.seeds is None else self.seeds
        checks = [
            (seeds >= 1, f"--seeds {seeds}: a study needs at least 1 seed"),
            (self.split_seeds >= 1, f"--split-seeds {self.split_seeds}: must be at least 1"),
            (self.workers >= 1, f"--workers {self.workers}: must be at least 1"),
            (self.min_test_routes >= 1, "--min-test-routes must be at least 1"),
            (bool(self.sweep), "--sweep needs one or more sigmas, e.g. 0,0.1,0.2"),
        ]
        for ok, message in checks:
            if not ok:
                raise UsageError(message)
        for sigma in self.sweep:
            if not (math.isfinite(sigma) and 0 <= sigma <= 1):
                raise UsageError(f"--sweep sigma {sigma:g}: must be finite and in [0, 1]")
        sweep = tuple(sorted({round(float(s), 6) for s in self.sweep}))
        return replace(self, seeds=seeds, sweep=sweep)

    def with_file(self, path: Path) -> StudyConfig:
        """The study with a `pipeline train` settings file's DCG and DRIVE settings as overrides
        (top-level optimiser settings apply to both stages)."""
        file = read_settings(path)
        if file.run:
            raise UsageError(f"--config {path}: a study takes its inputs from its own options")
        dcg = {k: v for k, v in file.shared.items() if k in DCG_SETTINGS}
        drive = {k: v for k, v in file.shared.items() if k in DRIVE_SETTINGS}
        return replace(self, dcg={**dcg, **file.dcg}, drive={**drive, **file.drive})

    def dcg_settings(self, seed: int) -> dict[str, Any]:
        """DCG's settings for one seed: the preset's, then the overrides, then the seed."""
        return {**PRESETS[self.preset].dcg, **self.dcg, "seed": seed}

    def drive_settings(self, seed: int) -> dict[str, Any]:
        """DRIVE's settings for one seed, built the same way."""
        return {**PRESETS[self.preset].drive, **self.drive, "seed": seed}

    def id_params(self) -> dict[str, Any]:
        """What the study's id covers (workers and the route floor change no result)."""
        return {
            "seeds": self.seeds,
            "preset": self.preset,
            "ablation": self.ablation,
            "split_seeds": self.split_seeds,
            "sweep": list(self.sweep),
            "dcg": self.dcg,
            "drive": self.drive,
        }
