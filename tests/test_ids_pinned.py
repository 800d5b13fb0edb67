"""Artefact ids pinned from before the package layout moved (issue 13): moving code changes none.

The hex strings below were computed on the flat layout (commit 38a692f) with the same calls;
they are the one legitimate hard-coded result in the suite, since they prove ids did not drift.
The prepare and embed ids were re-pinned on purpose by issue 16 (synthetic raw SCHEMA_VERSION 2,
whose segments sometimes start their logs after the first frame, and the new prepare parameters
grid_start and lead_max_distance_m). The run ids were re-pinned once, on purpose, by issue 14:
runs schema 2 (`bias` became mean_error / abs_mean_error) and DRIVE's new settings
(concept_scale, pgd_step) define new runs. The factory and toy ids are still the flat layout's.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline.core.workspace import Workspace
from pipeline.embed.stage import embed
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from tests.factories.dataset import make_dataset
from tests.factories.toy import toy_workspace
from training.dcg.config import preset_config
from training.dcg.train import train_dcg
from training.drive.config import drive_config
from training.drive.train import train_drive

SMALL = PrepareConfig(
    segment_steps=16, min_steps=4, max_no_lead_share=1.0, split_fractions=(0.5, 0.25, 0.25)
)
DCG_TINY = dict(d_model=16, ffn=32, heads=2, head_hidden=16, layers=2, epochs=1, lr=3e-3)
DRIVE_TINY = dict(k1=3, k2=3, adapter_hidden=8, epochs=1, lr=1e-3, pgd_steps=1)


def test_prepare_and_embed_ids_are_unchanged(tmp_path: Path) -> None:
    ws = Workspace(tmp_path)
    source = SourceSpec(kind="synthetic", segments=2, seconds=4.0, seed=3)
    prepared = prepare(ws, source=source, config=SMALL)
    assert prepared.dataset_id == "165ef3a83646c21b"
    embedded = embed(ws, dataset=prepared.dataset_id, clip="tiny", concepts=[], noise=(0.1,))
    assert embedded.image_id == "80ead8dbc776ba6b"


def test_factory_and_toy_ids_are_unchanged(tmp_path: Path) -> None:
    assert make_dataset(Workspace(tmp_path / "factory")) == "74176219d43551ff"
    toy = toy_workspace(tmp_path / "toy")
    assert (toy.dataset, toy.embeddings) == ("a5932026c8a0890d", "43dacacaccb3e3e1")
    assert (toy.concepts, toy.text) == ("1df6dc6c2eea2d82", "494d96fe8c87dfad")


@pytest.mark.usefixtures("one_thread")
def test_dcg_and_drive_run_ids_are_unchanged(tmp_path: Path) -> None:
    toy = toy_workspace(tmp_path)
    config = preset_config("demo", **DCG_TINY)
    dcg = train_dcg(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts, config=config)
    assert dcg.run_id == "0c7c13840b901004"
    drive = train_drive(toy.ws, from_run=dcg.run_id, config=drive_config("demo", **DRIVE_TINY))
    assert drive.run_id == "66042db70896bc6f"
