"""`build_report`: read the results, write every file of results/report/, swap it into place."""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

from pipeline.core.errors import UsageError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from pipeline.results.report import render
from pipeline.results.report.data import ReportData, run_label
from pipeline.results.report.frames import LEFT, NEW, FrameCard, browser_conditions, frame_cards
from pipeline.results.report.page import PageInputs, render_page
from pipeline.results.report.plots import metric_plots
from pipeline.results.report.protocol import protocol_lines
from pipeline.results.report.segments import SEGMENTS, segment_plots
from pipeline.results.report.tables import Table, table1, table2

log = logging.getLogger(__name__)

REPORT_DIR = "report"
PLOTS_DIR = "plots"
FRAMES_DIR = "frames"
SEGMENTS_DIR = "segments"
PAGE = "index.html"
FILES = {"report": "report.md", "meta": "report.json"}
TABLE_STEMS = ("table1", "table2")
DEFAULT_K = 10
DEFAULT_FRAMES = 24
UNTRAINED_NOTE = (
    "clip_untrained: the CLIP model had no pretrained weights, so concept scores and top-k "
    "concepts carry no meaning about the scene; the figures test the machinery only."
)


@dataclass
class Report:
    """What `build_report` wrote."""

    path: Path
    table1: str
    table2: str
    runs: list[str]
    clip_untrained: bool
    plots: list[Path] = field(default_factory=list)
    page: Path | None = None
    frames: int = 0


def _check_counts(frames: int, segments: int) -> None:
    for option, value in (("--frames", frames), ("--segments", segments)):
        if value < 0:
            raise UsageError(f"{option} {value}: must be 0 or more")


def _pick_k(data: ReportData, k: int | None) -> int:
    """--k if it was evaluated; by default 10, else the smallest evaluated size."""
    if k is None:
        return DEFAULT_K if DEFAULT_K in data.ks or not data.ks else data.ks[0]
    if k not in data.ks:
        raise UsageError(f"--k {k} was not evaluated; evaluated sizes: {data.ks or 'none'}")
    return k


def _write_tables(staging: Path, tables: list[Table], note: list[str]) -> list[dict[str, str]]:
    """Each table as .md (with the untrained note), .csv and .tex; the page's links to them."""
    links = []
    for stem, table in zip(TABLE_STEMS, tables, strict=True):
        files = {
            f"{stem}.md": "\n".join([*note, render.markdown(table)]) + "\n",
            f"{stem}.csv": render.to_csv(table),
            f"{stem}.tex": "".join(f"% {n}\n" for n in note) + render.latex(table),
        }
        for name, text in files.items():
            (staging / name).write_text(text, encoding="utf-8")
        links.append({name.rsplit(".", 1)[1].upper(): name for name in files})
    return links


def _concepts_markdown(concepts) -> str:
    def one(c) -> str:
        text = c.statement.replace("|", "\\|")
        return f"~~{text}~~" if c.state == LEFT else f"**{text}** (new)" if c.state == NEW else text

    return "; ".join(one(c) for c in concepts)


def _frames_markdown(cards: list[FrameCard], k: int) -> list[str]:
    """The frame browser in Markdown: image link, truth, and each model's concepts."""
    lines = [f"New concepts in **bold**, concepts that left the top-{k} ~~struck through~~.", ""]
    for card in cards:
        image = f"![frame]({card.image})" if card.image else f"(no image: {card.image_note})"
        truth = ", ".join(
            f"{t} {v:.2f}" if v is not None else f"{t} –" for t, v in card.truth.items()
        )
        lines += [
            f"### {card.segment_id} frame {card.frame_index}",
            "",
            image,
            "",
            f"truth: {truth}",
            "",
        ]
        for model in card.models:
            for condition, concepts in model.concepts.items():
                if not concepts:
                    continue
                v = model.overlap[condition]
                vk = "" if v is None else f" (V_{k} {v:.2f})"
                lines.append(f"- {model.model} {condition}{vk}: {_concepts_markdown(concepts)}")
        lines.append("")
    return lines


def _markdown(data: ReportData, tables: list[Table], plots, cards, note, k: int) -> str:
    """report.md: the runs, both tables with legends, the protocol, the plots and the frames'
    concepts."""
    body = [
        f"# Evaluation report ({data.split} split)",
        "",
        *note,
        "## Runs",
        "",
        *(f"- {run_label(r)}: run {r['run_id']}, clip {r['clip']}" for r in data.runs),
        "",
    ]
    for table in tables:
        body += [render.markdown(table), ""]
    body += ["## Protocol", "", *(f"- {line}" for line in protocol_lines(data.runs)), ""]
    body += ["## Plots", "", *(f"![{p.stem}]({PLOTS_DIR}/{p.name})" for p in plots), ""]
    body += ["## Frames", "", *_frames_markdown(cards, k)]
    return "\n".join(body) + "\n"


def _draw(data: ReportData, k: int, frames: int, segments: int, staging: Path):
    """The plots, the frame cards and the segment figures, with a progress bar (seconds each)."""
    with progress_bar("report", 3) as bar:
        plots = metric_plots(data, k, staging / PLOTS_DIR)
        bar.update(0, advance=1, rate="plots")
        cards = frame_cards(data, k, frames, staging / FRAMES_DIR)
        bar.update(0, advance=1, rate="frames")
        traces = segment_plots(data, k, segments, staging / SEGMENTS_DIR)
        bar.update(0, advance=1, rate="segments")
    return plots, cards, traces


def _meta(data: ReportData, k: int, generated: datetime, plots, cards, traces) -> dict:
    """report.json: what the report was made from and what it shows."""
    return {
        "runs": data.run_ids,
        "split": data.split,
        "k": k,
        "clip_untrained": data.clip_untrained,
        "generated_at": generated.isoformat(),
        "plots": plots,
        "frames": [[c.segment_id, c.frame_index] for c in cards],
        "segments": [s.segment_id for s in traces],
    }


def _frames_note(cards: list[FrameCard]) -> str:
    """Why no frame shows an image (the dataset is missing, say), for the top of the browser."""
    if cards and all(c.image is None for c in cards):
        return cards[0].image_note
    return ""


def _replace_dir(staging: Path, final: Path) -> None:
    """Swap a freshly built folder into place (the old one is removed after the rename)."""
    old = final.with_name(f".{final.name}.old{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(staging, final)
    shutil.rmtree(old, ignore_errors=True)


def build_report(
    ws: Workspace,
    *,
    runs: Sequence[str] | None = None,
    split: str = "test",
    k: int | None = None,
    frames: int = DEFAULT_FRAMES,
    segments: int = SEGMENTS,
) -> Report:
    """Write results/report/ (Markdown, CSV, LaTeX, plots, index.html) for the evaluated runs."""
    _check_counts(frames, segments)
    data = ReportData(ws, runs, split)
    k = _pick_k(data, k)
    note = [UNTRAINED_NOTE, ""] if data.clip_untrained else []
    tables = [table1(data, k), table2(data, k)]
    final = res.results_dir(ws) / REPORT_DIR
    staging = final.with_name(f".{REPORT_DIR}.staging{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    (staging / PLOTS_DIR).mkdir(parents=True)
    links = _write_tables(staging, tables, note)
    plots, cards, traces = _draw(data, k, frames, segments, staging)
    pngs = [p for p in plots if p.suffix == ".png"]
    (staging / FILES["report"]).write_text(
        _markdown(data, tables, pngs, cards, note, k), encoding="utf-8"
    )
    generated = datetime.now(timezone.utc)
    page = PageInputs(
        title=f"Evaluation report ({split} split)",
        meta=f"{len(data.runs)} runs · top-{k} concepts · generated {generated:%Y-%m-%d %H:%M} UTC",
        runs=data.runs,
        untrained_note=UNTRAINED_NOTE if data.clip_untrained else None,
        tables=list(zip(tables, links, strict=True)),
        protocol=protocol_lines(data.runs),
        plots=[(f"{PLOTS_DIR}/{p.name}", f"{PLOTS_DIR}/{p.stem}.svg") for p in pngs],
        cards=cards,
        conditions=[c.label for c in browser_conditions(data)],
        k=k,
        segments=traces,
        frames_note=_frames_note(cards),
    )
    (staging / PAGE).write_text(render_page(page), encoding="utf-8")
    meta = _meta(data, k, generated, [p.name for p in plots], cards, traces)
    (staging / FILES["meta"]).write_text(json.dumps(meta, indent=2) + "\n")
    _replace_dir(staging, final)
    log.info("report: %s (%d frames, %d segments)", final / PAGE, len(cards), len(traces))
    return Report(
        final,
        render.markdown(tables[0]),
        render.markdown(tables[1]),
        data.run_ids,
        data.clip_untrained,
        [final / PLOTS_DIR / p.name for p in pngs],
        final / PAGE,
        len(cards),
    )
