"""Concept-score quality of the trained tiny CLIP: `clip check` AUROC, untrained and trained.

Trains the tiny CLIP with the default recipe on one synthetic dataset of short segments and
checks it on another, generated with another seed (other routes, looks and traffic), so every
check frame is unseen. Prints both checks. The target: a trained mean AUROC >= 0.8, where the
untrained CLIP is near 0.5. Takes about 20 minutes on 2 CPU cores; a rerun with the same
--workspace reuses what the first one made.

    .venv/bin/python bench/clip_quality.py [--train-segments 200] [--test-segments 80]
        [--workspace DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.clip.check import CheckResult, check_clip
from pipeline.clip.source import TINY
from pipeline.clip.train import train_clip
from pipeline.core.workspace import Workspace
from pipeline.demo import prepare_scenes

SECONDS = 4.0
TRAIN_SPLITS = (0.85, 0.15, 0.0)
TEST_SPLITS = (0.0, 0.0, 1.0)


def show(check: CheckResult) -> None:
    per = ", ".join(f"{a} {v:.3f}" for a, v in check.per_attribute().items())
    print(f"{check.clip:24s} untrained={check.clip_untrained}: mean {check.mean:.3f} ({per})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-segments", type=int, default=200)
    parser.add_argument("--test-segments", type=int, default=80)
    parser.add_argument("--workspace", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace(args.workspace or Path(tmp))
        common = {"seconds": SECONDS, "workers": 2}
        train = prepare_scenes(
            ws, segments=args.train_segments, seed=11, splits=TRAIN_SPLITS, **common
        ).dataset_id
        test = prepare_scenes(
            ws, segments=args.test_segments, seed=12, splits=TEST_SPLITS, **common
        ).dataset_id
        trained = train_clip(ws, dataset=train, init=TINY)
        print(f"trained {trained.spec} on {trained.frames} in {trained.seconds:.0f} s")
        for clip in (TINY, trained.spec):
            show(check_clip(ws, clip=clip, dataset=test, split="test"))


if __name__ == "__main__":
    main()
