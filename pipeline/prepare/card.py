"""The dataset's metadata: signal statistics and the Hugging Face data card.

The card is a `huggingface_hub` DatasetCard: its YAML header comes from DatasetCardData (the
Hub's own schema: configs, `dataset_info` features with `dtype: image`, splits), its text from
data_cards/dataset_card.md. It names no local path, so the same card is true after a copy or a
`pipeline publish`.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from string import Template

import numpy as np
import pyarrow as pa
from huggingface_hub import DatasetCard, DatasetCardData

from pipeline.comma2k19 import layout
from pipeline.prepare import format as fmt

TEMPLATE = Path(__file__).resolve().parents[2] / "data_cards" / "dataset_card.md"
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)


def signal_stats(tables: dict[str, pa.Table]) -> dict:
    """Count, nulls, mean, std, min, max and quantiles of each signal, per split and overall."""

    def describe(values: np.ndarray) -> dict:
        finite = values[np.isfinite(values)]
        entry = {"count": int(finite.size), "null": int(values.size - finite.size)}
        if finite.size:
            entry.update(
                mean=float(finite.mean()),
                std=float(finite.std()),
                min=float(finite.min()),
                max=float(finite.max()),
                quantiles={str(q): float(np.quantile(finite, q)) for q in QUANTILES},
            )
        return entry

    stats: dict = {}
    for signal in fmt.SIGNALS:
        columns = {
            split: t.column(signal).to_numpy(zero_copy_only=False).astype(np.float64)
            for split, t in tables.items()
        }
        entry = {split: describe(v) for split, v in columns.items()}
        joined = np.concatenate(list(columns.values())) if columns else np.zeros(0)
        entry["all"] = describe(joined)
        stats[signal] = entry
    return stats


def _feature(name: str, kind: pa.DataType) -> dict:
    """One column as the Hub's `dataset_info.features` lists it (image, struct or dtype)."""
    if name == fmt.IMAGE:
        return {"name": name, "dtype": "image"}
    if pa.types.is_struct(kind):
        return {"name": name, "struct": [_feature(f.name, f.type) for f in kind]}
    return {"name": name, "dtype": fmt.hf_feature(name, kind)["dtype"]}


def _size_category(rows: int) -> str:
    if rows < 1000:
        return "n<1K"
    exponent = int(math.log10(rows))
    bounds = {3: "1K<n<10K", 4: "10K<n<100K", 5: "100K<n<1M", 6: "1M<n<10M"}
    return bounds.get(exponent, "10M<n<100M")


def card_data(info: dict) -> DatasetCardData:
    """The card's YAML header: what the Hub reads to show and load the dataset."""
    splits, source = info["splits"], info["source"]
    present = [s for s in fmt.SPLITS if splits.get(s, {}).get("frames")]
    return DatasetCardData(
        license="mit",
        pretty_name=f"Comma2k19 prepared for DCG ({source.get('source')})",
        source_datasets=["commaai/comma2k19" if source.get("source") == "hub" else "original"],
        task_categories=["robotics"],
        tags=["driving", "comma2k19", "concept-bottleneck"],
        size_categories=[_size_category(info["frames"])],
        configs=[
            {
                "config_name": "default",
                "data_files": [{"split": s, "path": f"data/{s}-*.parquet"} for s in present],
            }
        ],
        dataset_info={
            "features": [_feature(f.name, f.type) for f in fmt.FRAME_SCHEMA],
            "splits": [
                {"name": s, "num_bytes": splits[s]["bytes"], "num_examples": splits[s]["frames"]}
                for s in present
            ],
            "dataset_size": sum(splits[s]["bytes"] for s in present),
        },
    )


def render_card(info: dict) -> str:
    """The data card for a dataset from its info.json contents."""
    config, splits, rejects = info["parameters"], info["splits"], info["rejections"]
    present = [s for s in fmt.SPLITS if splits.get(s, {}).get("frames")]
    data = card_data(info)
    values = {
        "pretty_name": data.pretty_name,
        "dataset_id": info["id"],
        "schema_version": fmt.SCHEMA_VERSION,
        "step_s": 1 / config["fps"],
        "source_text": source_text(info["source"]),
        "count_rows": "\n".join(
            f"| {s} | {splits[s]['segments']} | {splits[s]['frames']} |" for s in present
        ),
        "rejected": sum(rejects.values()),
        "reject_summary": _reject_summary(rejects, info.get("read_errors", [])),
        "lead_reference": lead_reference(),
        "column_dictionary": column_dictionary(),
        "citations": CITATIONS,
        **config,
    }
    body = Template(TEMPLATE.read_text()).substitute(values)
    return str(DatasetCard(f"---\n{data.to_yaml()}\n---\n\n{body}"))


def _reject_summary(rejects: dict[str, int], read_errors: list[str]) -> str:
    """Counts per reason, and a warning when some segments could not even be read."""
    text = ", ".join(f"{k}: {v}" for k, v in sorted(rejects.items())) or "none"
    if read_errors:
        text += (
            f" ({len(read_errors)} of them unreadable bytes: bad CRC, truncated member or I/O "
            "error; the source copy is damaged)"
        )
    return text


def lead_reference() -> str:
    """What lead_distance_m measures, from the format constants, for the card and README."""
    offset = layout.LEAD_DISTANCE_OFFSET_M
    shift = f"plus {offset:g} m" if offset else "with no offset"
    return (
        f"measured from {layout.RADAR_REFERENCE_POINT}, {shift}; openpilot's processed lead "
        "(`radarState`, which DCG's preprocessing read) may be referenced to another point "
        "(its vision leads are shifted by RADAR_TO_CAMERA = 1.52 m)"
    )


def config_dict(config: object) -> dict:
    """A dataclass config as plain JSON-able values."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


def source_text(source: dict) -> str:
    """The source as a list; a local path shows as its last part (the card names no path)."""
    lines = []
    for key, value in sorted(source.items()):
        if isinstance(value, str) and Path(value).is_absolute():
            value = Path(value).name
        lines.append(f"- {key}: `{value}`")
    return "\n".join(lines)


def column_dictionary() -> str:
    """Every column of FRAME_SCHEMA with its type and meaning (units included), as a table."""
    lines = ["| column | type | meaning |", "|---|---|---|"]
    for f in fmt.FRAME_SCHEMA:
        kind = "image" if f.name == fmt.IMAGE else str(f.type)
        if pa.types.is_struct(f.type):
            kind = "struct"
        lines.append(f"| `{f.name}` | {kind} | {COLUMN_DOCS[f.name]} |")
    return "\n".join(lines)


COLUMN_DOCS = {
    "segment_id": "Comma2k19 segment, `<dongle>|<route time>/<segment number>`",
    "route_id": "the segment's route, `<dongle>|<route time>` (splits keep routes whole)",
    "chunk": "Comma2k19 chunk number (1-10)",
    "frame_index": "step within the segment at the dataset's fps, from 0",
    "source_frame_index": "frame of the segment's 20 fps video this step took",
    "t_boot": "the frame's time on the boot clock, seconds",
    "image": "the frame, JPEG (a `datasets` Image: PIL image on load)",
    "steering_angle_deg": "steering wheel angle, degrees (CAN), null outside CAN coverage",
    "speed_mps": "vehicle speed, m/s (CAN), null outside CAN coverage",
    "lead_distance_m": "distance to the lead vehicle, metres (radar), null without a lead",
    "lead_rel_speed_mps": "lead vehicle's speed relative to ours, m/s (radar), null without",
    "can_covered": "the frame lies within the CAN logs' coverage",
    "split": "train, validation or test",
    "scene": "synthetic data only: the rendered scene's attributes (time of day, weather, ...)",
}
CITATIONS = """```bibtex
@article{schafer2018commute,
  title   = {A Commute in Data: The comma2k19 Dataset},
  author  = {Sch{\\"a}fer, Harald and Santana, Eder and Haden, Andrew and Biasini, Riccardo},
  journal = {arXiv preprint arXiv:1812.05752},
  year    = {2018}
}
@inproceedings{echterhoff2024gridlock,
  title     = {Driving through the Concept Gridlock: Unraveling Explainability Bottlenecks in
               Automated Driving},
  author    = {Echterhoff, Jessica and Yan, An and Han, Kyungtae and Abdelraouf, Amr and
               Gupta, Rohit and McAuley, Julian},
  booktitle = {Proceedings of the IEEE/CVF Winter Conference on Applications of Computer
               Vision (WACV)},
  pages     = {7346--7355},
  year      = {2024}
}
@misc{lai2024drive,
  title        = {DRIVE: Dependable Robust Interpretable Visionary Ensemble Framework in
                  Autonomous Driving},
  author       = {Lai, Songning and Xue, Tianlang and Xiao, Hongru and Hu, Lijie and Wu, Jiemin
                  and Feng, Ninghui and Guan, Runwei and Liao, Haicheng and Li, Zhenning and
                  Yue, Yutao},
  howpublished = {arXiv preprint},
  year         = {2024}
}
```"""
