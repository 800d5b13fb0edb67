"""A small results sample (runs, metrics, top-k concepts, concepts) for the query, report and
results tests."""

from __future__ import annotations

import json

from pipeline.core.workspace import Workspace
from pipeline.results import tables as res

DCG, DRIVE = "dcg0000000000001", "drive000000000002"
SET = "set0000000000001"


def metric_rows(run_id: str, *, split: str = "test", scale: float = 1.0) -> list[dict]:
    """Clean, P1 at two sigmas, P3 with two draws: MAE per task and V_10 for each."""
    rows = []
    conditions = [("clean", 0.0, 0), ("p1", 0.03, 0), ("p1", 0.08, 0)]
    conditions += [("p3", 0.01, 0), ("p3", 0.01, 1)]
    for i, (perturbation, level, draw) in enumerate(conditions):
        base = {"run_id": run_id, "split": split, "perturbation": perturbation}
        base.update(level=level, draw=draw)
        rows.append(
            {
                **base,
                "task": "angle",
                "metric": "mae",
                "k": None,
                "value": scale * (2.0 + i),
                "n": 40,
            }
        )
        rows.append(
            {
                **base,
                "task": "distance",
                "metric": "mae",
                "k": None,
                "value": scale * (5.0 + i),
                "n": 30,
            }
        )
        if perturbation != "clean":
            rows.append(
                {
                    **base,
                    "task": "concepts",
                    "metric": "overlap",
                    "k": 10,
                    "value": 1.0 - 0.1 * i,
                    "n": 40,
                }
            )
    return rows


PROTOCOL = {
    "dcg": {"telemetry": "previous", "p3_scope": "model", "eval_pgd": None},
    "drive": {
        "telemetry": "previous",
        "p3_scope": "model",
        "eval_pgd": {"space": "embedding", "step": "l2", "norm": "l2", "eps": 0.08},
        "concept_scale": "cos",
        "bottleneck_scale": "logit",
        "train_pgd": {"space": "pixel", "step": "paper", "norm": "linf", "eps": 0.08},
        "attack_objective": [
            {"epoch": 1, "start": 0.5, "end": 0.75},
            {"epoch": 2, "start": 0.25, "end": 0.5},
        ],
    },
}


def run_row(run_id: str, stage: str, *, losses: str | None = None, untrained: bool = True):
    return {
        "run_id": run_id,
        "stage": stage,
        "task": "multitask",
        "losses": losses,
        "concepts": SET,
        "clip": "tiny",
        "clip_untrained": untrained,
        "parent_run": DCG if stage == "drive" else None,
        "seed": 0,
        "split": "test",
        "protocol": json.dumps(PROTOCOL[stage]),
    }


def topk_rows(run_id: str) -> list[dict]:
    rows = []
    for frame in range(4):
        for rank in (1, 2):
            rows.append(
                {
                    "run_id": run_id,
                    "split": "test",
                    "condition": "clean",
                    "perturbation": "clean",
                    "level": 0.0,
                    "draw": 0,
                    "segment_id": "d|r/0",
                    "frame_index": frame,
                    "concept_set": SET,
                    "rank": rank,
                    "concept_index": (frame + rank) % 3,
                    "score": 30.0 - rank,
                }
            )
    return rows


def concept_rows() -> list[dict]:
    statements = ["a photo of a truck", "a photo of a curve", "a photo of rain"]
    return [
        {"set_id": SET, "concept_index": i, "statement": s, "operation": "shipped"}
        for i, s in enumerate(statements)
    ]


def write_sample(ws: Workspace, *, untrained: bool = True) -> None:
    """Two evaluated runs (DCG and DRIVE with all four losses) with metrics and top concepts."""
    runs = [
        run_row(DCG, "dcg", untrained=untrained),
        run_row(DRIVE, "drive", losses="ci,si,co,so", untrained=untrained),
    ]
    res.publish(
        ws,
        {
            "metrics": metric_rows(DCG) + metric_rows(DRIVE, scale=0.9),
            "concept_topk": topk_rows(DCG) + topk_rows(DRIVE),
            "concepts": concept_rows(),
            "runs": runs,
        },
    )
