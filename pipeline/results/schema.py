"""The column schemas of the results tables (their files, keys and layout are in tables.py)."""

import pyarrow as pa

_CONDITION = [
    pa.field("condition", pa.string(), nullable=False),
    pa.field("perturbation", pa.string(), nullable=False),
    pa.field("level", pa.float64(), nullable=False),
    pa.field("draw", pa.int32(), nullable=False),
]
_FRAME = [
    pa.field("segment_id", pa.string(), nullable=False),
    pa.field("frame_index", pa.int32(), nullable=False),
]

RUNS_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("stage", pa.string(), nullable=False),
        pa.field("train_task", pa.string()),
        pa.field("losses", pa.string()),
        pa.field("dataset", pa.string()),
        pa.field("embeddings", pa.string()),
        pa.field("concepts", pa.string()),
        pa.field("text_embeddings", pa.string()),
        pa.field("clip", pa.string()),
        pa.field("clip_untrained", pa.bool_()),
        pa.field("parent_run", pa.string()),
        pa.field("seed", pa.int64()),
        pa.field("preset", pa.string()),
        pa.field("hyperparameters", pa.string()),
        pa.field("protocol", pa.string()),
        pa.field("best_epoch", pa.int32()),
        pa.field("epochs", pa.int32()),
        pa.field("train_seconds", pa.float64()),
        pa.field("eval_split", pa.string()),
        pa.field("eval_seconds", pa.float64()),
        pa.field("evaluated_at", pa.timestamp("us", tz="UTC")),
    ]
)
METRICS_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("perturbation", pa.string(), nullable=False),
        pa.field("level", pa.float64(), nullable=False),
        pa.field("draw", pa.int32(), nullable=False),
        pa.field("head", pa.string(), nullable=False),
        pa.field("metric", pa.string(), nullable=False),
        pa.field("k", pa.int32()),
        pa.field("value", pa.float64()),
        pa.field("n", pa.int64(), nullable=False),
    ]
)
PREDICTIONS_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        *_CONDITION,
        *_FRAME,
        pa.field("head", pa.string(), nullable=False),
        pa.field("target", pa.float32()),
        pa.field("prediction", pa.float32()),
    ]
)
CONCEPT_TOPK_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        *_CONDITION,
        *_FRAME,
        pa.field("concept_set", pa.string(), nullable=False),
        pa.field("rank", pa.int16(), nullable=False),
        pa.field("concept_index", pa.int32(), nullable=False),
        pa.field("score", pa.float32(), nullable=False),
    ]
)
CONCEPTS_SCHEMA = pa.schema(
    [
        pa.field("set_id", pa.string(), nullable=False),
        pa.field("concept_index", pa.int32(), nullable=False),
        pa.field("statement", pa.string(), nullable=False),
        pa.field("operation", pa.string()),
        pa.field("parent", pa.string()),
        pa.field("rate", pa.float64()),
    ]
)
CLIP_CHECK_SCHEMA = pa.schema(
    [
        pa.field("clip", pa.string(), nullable=False),
        pa.field("clip_untrained", pa.bool_()),
        pa.field("concepts", pa.string(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("attribute", pa.string()),
        pa.field("value", pa.string()),
        pa.field("headline", pa.bool_()),
        pa.field("auroc", pa.float64()),
        pa.field("n_pos", pa.int64()),
        pa.field("n_neg", pa.int64()),
        pa.field("pos_routes", pa.int64()),
        pa.field("neg_routes", pa.int64()),
        pa.field("statements", pa.int64()),
        pa.field("top_k_share", pa.float64()),
        pa.field("checked_at", pa.timestamp("ms", tz="UTC")),
    ]
)

# `pipeline study`: one figure per row (kind: cell, paired, instability_reduction, mae_ratio,
# baseline), mean over seeds and its 95 % interval.
STUDY_SUMMARY_SCHEMA = pa.schema(
    [
        pa.field("study_id", pa.string(), nullable=False),
        pa.field("kind", pa.string(), nullable=False),
        pa.field("model", pa.string(), nullable=False),
        pa.field("perturbation", pa.string(), nullable=False),
        pa.field("level", pa.float64(), nullable=False),
        pa.field("head", pa.string(), nullable=False),
        pa.field("metric", pa.string(), nullable=False),
        pa.field("k", pa.int32()),
        pa.field("n", pa.int64(), nullable=False),
        pa.field("mean", pa.float64()),
        pa.field("low", pa.float64()),
        pa.field("high", pa.float64()),
    ]
)
