"""Engine overhead of `--distributor ray`: prepare and embed on Ray over the local engine.

Renders synthetic segments once, then times, with the same worker count, prepare with the
local process pool and with one Ray task per segment, and embed in this process (torch on
every core) and on one Ray actor per CPU (tiny CLIP, the default noise sigmas). The Ray
instance (the engine's local one: loopback, no dashboard, workers not niced, as many CPUs as
--workers) is started once before the timed region, as a cluster would be, and its start-up
is printed apart; each timed Ray run still pays its own workspace probe and worker start.
Prints the load average at start and end (the figures mean little on a loaded machine), each
wall time and the ratio ray / local (target: at most 1.15x). Every run starts from an empty
workspace, so nothing is a cache hit.

    .venv/bin/python bench/distribute.py [--segments 8] [--seconds 60] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.core import ray_engine
from pipeline.core.workspace import Workspace
from pipeline.embed.stage import embed
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from pipeline.synthetic.generate import generate_synthetic

CONFIG = PrepareConfig(max_no_lead_share=1.0, min_steps=1)


def time_prepare(tree: Path, ws: Workspace, workers: int, engine: str) -> tuple[float, str]:
    """Wall seconds of one prepare of the tree into an empty workspace, and the dataset id."""
    start = time.perf_counter()
    source = SourceSpec(kind="dir", path=tree)
    result = prepare(ws, source=source, config=CONFIG, workers=workers, distributor=engine)
    return time.perf_counter() - start, result.dataset_id


def time_embed(ws: Workspace, engine: str) -> float:
    """Wall seconds of embedding the workspace's dataset (tiny CLIP, no concept sets)."""
    start = time.perf_counter()
    embed(ws, clip="tiny", concepts=[], device="cpu", distributor=engine)
    return time.perf_counter() - start


def _load() -> str:
    """The 1, 5 and 15 minute load averages, for reading the times on a shared machine."""
    return " ".join(f"{v:.1f}" for v in os.getloadavg()) + f" ({os.cpu_count()} cores)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--segments", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    print(f"load average at start: {_load()}")
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        raw = generate_synthetic(
            Workspace(scratch / "gen"), segments=args.segments, seed=0, seconds=args.seconds
        )
        started = time.perf_counter()
        ray = ray_engine.load_ray(local=True)
        ray.init(**ray_engine.local_instance(args.workers), logging_level="WARNING")
        startup = time.perf_counter() - started
        print(f"ray start-up (once per cluster, not in the times below): {startup:.1f} s")
        seconds, ids = {}, {}
        for engine in ("local", "ray"):
            ws = Workspace(scratch / engine)
            seconds["prepare", engine], ids[engine] = time_prepare(
                raw.root, ws, args.workers, engine
            )
            seconds["embed", engine] = time_embed(ws, engine)
        ray.shutdown()
    assert ids["local"] == ids["ray"], "the engines made different datasets"
    print(f"segments={args.segments} seconds={args.seconds:g} workers={args.workers}")
    for stage in ("prepare", "embed"):
        local, remote = seconds[stage, "local"], seconds[stage, "ray"]
        print(f"{stage}: local {local:.2f} s   ray {remote:.2f} s   ratio: {remote / local:.2f}x")
    print(f"load average at end: {_load()}")


if __name__ == "__main__":
    main()
