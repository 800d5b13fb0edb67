"""The dataset's metadata: signal statistics and the Hugging Face style data card."""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path
from string import Template

import numpy as np
import pyarrow as pa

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


def _features_yaml() -> str:
    lines = []
    for f in fmt.FRAME_SCHEMA:
        if pa.types.is_struct(f.type):
            lines.append(f"  - name: {f.name}\n    struct:")
            for sub in f.type:
                lines.append(f"    - name: {sub.name}\n      dtype: {_dtype(sub.type)}")
        else:
            lines.append(f"  - name: {f.name}\n    dtype: {_dtype(f.type)}")
    return "\n".join(lines)


def _dtype(t: pa.DataType) -> str:
    names = {pa.string(): "string", pa.binary(): "binary", pa.bool_(): "bool"}
    return names.get(t, str(t))


def _size_category(rows: int) -> str:
    if rows < 1000:
        return "n<1K"
    exponent = int(math.log10(rows))
    bounds = {3: "1K<n<10K", 4: "10K<n<100K", 5: "100K<n<1M", 6: "1M<n<10M"}
    return bounds.get(exponent, "10M<n<100M")


def render_card(dataset_dir: Path, info: dict) -> str:
    """The data card for a dataset from its info.json contents."""
    config = info["parameters"]
    splits = info["splits"]
    source = info["source"]
    present = [s for s in fmt.SPLITS if splits.get(s, {}).get("frames")]
    hub = source.get("source") == "hub"
    rejects = info["rejections"]
    values = {
        "pretty_name": f"Comma2k19 prepared for DCG ({source.get('source')})",
        "source_datasets": "- commaai/comma2k19" if hub else "- original",
        "size_category": _size_category(info["frames"]),
        "data_files": "\n".join(f"  - split: {s}\n    path: data/{s}-*.parquet" for s in present),
        "features": _features_yaml(),
        "splits": "\n".join(
            f"  - name: {s}\n    num_bytes: {splits[s]['bytes']}\n    "
            f"num_examples: {splits[s]['frames']}"
            for s in present
        ),
        "dataset_size": sum(splits[s]["bytes"] for s in present),
        "dataset_id": info["id"],
        "schema_version": fmt.SCHEMA_VERSION,
        "step_s": 1 / config["fps"],
        "source_text": "\n".join(f"- {k}: `{v}`" for k, v in sorted(source.items())),
        "count_rows": "\n".join(
            f"| {s} | {splits[s]['segments']} | {splits[s]['frames']} |" for s in present
        ),
        "rejected": sum(rejects.values()),
        "reject_summary": _reject_summary(rejects, info.get("read_errors", [])),
        "data_dir": str(dataset_dir),
        "lead_reference": lead_reference(),
        **config,
    }
    return Template(TEMPLATE.read_text()).substitute(values)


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
