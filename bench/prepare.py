"""Benchmark `pipeline prepare` against a bare PyAV decode of the same files, and its memory.

Prints: prepare time / bare decode time (target <= 1.25 with --workers 2 on 2 cores), and the
peak RSS of a prepare run over 4 and over 16 segments (should stay flat in segment count).

    .venv/bin/python bench/prepare.py [--segments 8] [--workers 2] [--seconds 60]
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import av

from pipeline.comma2k19.segment import discover_dir
from pipeline.core.workspace import Workspace
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from pipeline.synthetic.generate import generate_synthetic


def bare_decode(video: str) -> int:
    """Decode every frame of one HEVC file, as prepare does, and nothing else."""
    with av.open(video, format="hevc") as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        stream.codec_context.thread_count = 1
        return sum(1 for _ in container.decode(stream))


def time_bare(videos: list[str], workers: int) -> float:
    start = time.perf_counter()
    context = multiprocessing.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        list(pool.map(bare_decode, videos))
    return time.perf_counter() - start


def time_prepare_into(tree: Path, workers: int, ws: Workspace) -> float:
    config = PrepareConfig(max_no_lead_share=1.0, min_steps=1)
    start = time.perf_counter()
    prepare(ws, source=SourceSpec(kind="dir", path=tree), config=config, workers=workers)
    return time.perf_counter() - start


def peak_rss_mb(tree: Path, scratch: Path) -> float:
    """Peak RSS (MB) of a one-worker prepare of tree, in a fresh process."""
    ws = scratch / f"rss-{time.monotonic_ns()}"
    command = [sys.executable, __file__, "--rss-of", str(tree), str(ws)]
    out = subprocess.run(command, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def run_for_rss(tree: Path, ws: Path) -> None:
    """Child mode: prepare tree with one worker and print this process's peak RSS in MB."""
    time_prepare_into(tree, 1, Workspace(ws))
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)


def link_tree(root: Path, refs: list, target: Path) -> Path:
    """A tree holding some of root's segments, hard-linked (no copy of the videos)."""
    for ref in refs:
        dest = target / Path(ref.container).relative_to(root)
        shutil.copytree(ref.container, dest, copy_function=os.link)
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--segments", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--rss-of", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.rss_of:
        run_for_rss(*args.rss_of)
        return
    with tempfile.TemporaryDirectory() as tmp:
        scratch = Path(tmp)
        gen = Workspace(scratch / "gen")
        raw = generate_synthetic(gen, segments=16, seed=0, seconds=args.seconds, workers=2)
        refs = discover_dir(raw.root)
        subset = link_tree(raw.root, refs[: args.segments], scratch / "subset")
        videos = [str(Path(r.container) / "video.hevc") for r in refs[: args.segments]]
        bare = time_bare(videos, args.workers)
        full = time_prepare_into(subset, args.workers, Workspace(scratch / "timed"))
        print(f"segments={args.segments} workers={args.workers}")
        print(f"bare decode: {bare:.2f} s   prepare: {full:.2f} s   ratio: {full / bare:.2f}x")
        for count in (4, 16):
            small = link_tree(raw.root, refs[:count], scratch / f"tree{count}")
            print(f"peak RSS, {count} segments: {peak_rss_mb(small, scratch):.0f} MB")


if __name__ == "__main__":
    main()
