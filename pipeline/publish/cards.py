"""Model cards for `pipeline publish clip|run`: huggingface_hub ModelCards with the facts.

A trained CLIP's card says `library_name: open_clip` (so the Hub offers open_clip's loading
snippet), names its training dataset and lists its `pipeline clip check` AUROCs; a run's card
names its stage, inputs and validation figures. Neither names a local path.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from pipeline.core.workspace import Workspace
from pipeline.results import tables as results


def _auroc_rows(ws: Workspace, spec: str) -> list[dict]:
    rows = [r for r in results.read_table(ws, "clip_check").to_pylist() if r["clip"] == spec]
    return [r for r in rows if r["auroc"] is not None and not math.isnan(r["auroc"])]


def clip_card(ws: Workspace, clip_id: str, repo: str) -> str:
    """The model card of a trained CLIP (kind clip)."""
    from huggingface_hub import ModelCard, ModelCardData

    manifest = ws.manifest("clip", clip_id)
    dataset = manifest.extra.get("dataset", "")
    checks = _auroc_rows(ws, f"clip:{clip_id}")
    lines = [f"| {r['split']} | {r['attribute']}={r['value']} | {r['auroc']:.3f} |" for r in checks]
    table = (
        "\n".join(["| split | attribute | AUROC |", "|---|---|---|", *lines])
        if lines
        else ("No `pipeline clip check` results in the workspace it was published from.")
    )
    data = ModelCardData(
        library_name="open_clip",
        license="mit",
        tags=["clip", "open_clip", "driving", "comma2k19"],
        datasets=[dataset] if dataset else None,
    )
    body = f"""# {repo}

A CLIP trained by `pipeline clip train` (workspace id `{clip_id}`) on the frames and scene
captions of prepared dataset `{dataset}`, in open_clip's folder layout.

```python
import open_clip

model, preprocess = open_clip.create_model_from_pretrained("hf-hub:{repo}")
```

With `pipeline`: `--clip hf-hub:{repo}`.

## Concept-score AUROCs (`pipeline clip check`)

{table}
"""
    return str(ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}"))


def run_card(ws: Workspace, run_id: str, repo: str, config: dict) -> str:
    """The model card of a DCG or DRIVE training run (kind run)."""
    from huggingface_hub import ModelCard, ModelCardData

    extra = ws.manifest("run", run_id).extra
    inputs = config.get("inputs", {})
    data = ModelCardData(
        license="mit",
        tags=["driving", "comma2k19", "concept-bottleneck", config.get("stage", "")],
        datasets=[inputs["dataset"]] if inputs.get("dataset") else None,
    )
    summary = json.dumps({k: v for k, v in extra.items() if not isinstance(v, dict)}, indent=2)
    body = f"""# {repo}

A {config.get("stage", "").upper()} run trained by `pipeline train` (run id `{run_id}`).
`config.json` holds every setting (`pipeline train --config config.json` repeats it),
`checkpoints/best.pt` the best model by validation loss, `metrics.parquet` and `tensorboard/`
the per-epoch curves.

Inputs: {", ".join(f"{k} `{v}`" for k, v in sorted(inputs.items()) if isinstance(v, str))}.

```json
{summary}
```
"""
    return str(ModelCard(f"---\n{data.to_yaml()}\n---\n\n{body}"))


def write_card(folder: Path, text: str) -> None:
    """Write the README.md model card into the upload folder."""
    (folder / "README.md").write_text(text, encoding="utf-8")
