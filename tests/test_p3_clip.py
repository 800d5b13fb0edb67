"""P3 as the paper runs it: noise on every parameter, CLIP's towers included, on the tiny CLIP."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from tests.factories.models import tiny_model
from tests.factories.tiny_clip import tiny_clip_dcg
from training.evaluate import p3
from training.evaluate.grid import EvalGrid
from training.evaluate.stage import evaluate_run

pytestmark = pytest.mark.usefixtures("one_thread")

K = 3
FRAMES = {"train": 8, "validation": 4, "test": 4}


def _overlaps(ws: Workspace) -> list[float]:
    rows = pq.read_table(res.table_path(ws, "metrics")).to_pylist()
    return [
        r["value"]
        for r in rows
        if r["perturbation"] == "p3" and r["metric"] == res.OVERLAP and r["k"] == K
    ]


def test_p3_through_clip_moves_a_dcg_top_k_and_is_cached(tmp_path: Path) -> None:
    ws, run = tiny_clip_dcg(tmp_path / "ws", frames=FRAMES)
    grid = dict(p1=(), p2=(), p3=(0.03,), p3_draws=2, pgd=False, ks=(K,))

    evaluate_run(ws, run, grid=EvalGrid(**grid, p3_scope="head"))
    assert _overlaps(ws) == [1.0, 1.0]  # DCG's g has no parameters of its own
    evaluate_run(ws, run, grid=EvalGrid(**grid))
    moved = _overlaps(ws)
    assert len(moved) == 2 and max(moved) < 1.0  # CLIP's noise moves the concepts
    cached = sorted(m.id for m in ws.manifests(p3.KIND))
    assert len(cached) == 4  # (frames, statements) x 2 draws
    evaluate_run(ws, run, grid=EvalGrid(**grid))
    assert sorted(m.id for m in ws.manifests(p3.KIND)) == cached
    assert _overlaps(ws) == moved  # the same seeded draws, read back from the cache
    assert {m.extra["sigma"] for m in ws.manifests(p3.KIND)} == {0.03}


def test_models_sharing_a_parameter_name_get_the_same_noise() -> None:
    dcg = tiny_model(seed=0)
    student = tiny_model(seed=1, adapter_hidden=4)  # other values, an extra module
    seed = p3.draw_seed(0, 0.02, 1)
    noisy_dcg, noisy_student = p3.noisy_copy(dcg, 0.02, seed), p3.noisy_copy(student, 0.02, seed)
    name = "f.layers.0.attn.qkv.weight"
    noise = (dict(noisy_dcg.named_parameters())[name] - dict(dcg.named_parameters())[name]).detach()
    other = dict(noisy_student.named_parameters())[name] - dict(student.named_parameters())[name]
    assert torch.allclose(noise, other, atol=1e-6) and float(noise.std()) == pytest.approx(
        0.02, rel=0.3
    )
    elsewhere = p3.noisy_copy(dcg, 0.02, p3.draw_seed(0, 0.02, 2))
    assert not torch.equal(
        dict(elsewhere.named_parameters())[name], noisy_dcg.f.layers[0].attn.qkv.weight
    )
