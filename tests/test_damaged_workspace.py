"""Damaged workspace files and odd references give one-line errors, never a traceback.

Each test damages one artefact of a small workspace (a toy dataset, image and text caches, a
concept set and, where needed, a tiny DCG run) and checks the error names the file and the fix.
"""

from __future__ import annotations

import functools
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from concept_sets.perturb import perturb_sets
from pipeline.cli import app
from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import ALIASES, MANIFEST, Workspace, check_name
from pipeline.embed import cache, readers
from pipeline.embed import stage as embed
from pipeline.results import tables as res
from tests.factories.toy import Toy, toy_workspace
from training import runs
from training.dcg.config import preset_config
from training.dcg.train import train_dcg
from training.drive.config import drive_config
from training.evaluate.grid import EvalGrid
from training.evaluate.stage import evaluate_run

runner = CliRunner()
SMALL = {"train": 4, "validation": 2, "test": 2}
TINY = {"d_model": 8, "heads": 1, "ffn": 16, "head_hidden": 8, "layers": 1}
CLEAN_ONLY = EvalGrid(p1=(), p2=(), p3=(), pgd=False, ks=(3,))


@functools.cache
def _session_toy() -> tuple[Toy, str]:
    toy = toy_workspace(
        Path(tempfile.mkdtemp(prefix="pipeline-test-damaged-")) / "ws", splits=SMALL, steps=12
    )
    run = train_dcg(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts, config=_config())
    return toy, run.run_id


def _config(**overrides):
    return preset_config("demo", epochs=1, num_threads=1, **TINY, **overrides)


@pytest.fixture
def toy(tmp_path: Path) -> tuple[Toy, str]:
    """A private copy of the session's toy workspace and its DCG run id."""
    original, run_id = _session_toy()
    shutil.copytree(original.ws.root, tmp_path / "ws")
    ws = Workspace(tmp_path / "ws")
    return Toy(ws, *list(original.__dict__.values())[1:]), run_id


def _train(toy: Toy, **overrides):
    config = _config(**overrides)
    return train_dcg(toy.ws, embeddings=toy.embeddings, concepts=toy.concepts, config=config)


def _one_line_error(result, code: int, *needles: str) -> None:
    assert result.exit_code == code, result.output
    assert isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    for needle in needles:
        assert needle in result.output


# 1. References that cannot be an id, prefix or name.


@pytest.mark.parametrize("ref", ["/etc", "a**", "../datasets", "a[b", "x/y", "a\\b", ".."])
def test_odd_references_are_usage_errors(toy, ref):
    ws = toy[0].ws
    with pytest.raises(UsageError, match="bad dataset reference"):
        ws.resolve("dataset", ref)


@pytest.mark.parametrize("ref", ["/etc", "a**"])
def test_cli_odd_reference_is_one_line(toy, ref):
    ws = toy[0].ws
    result = runner.invoke(app, ["--workspace", str(ws.root), "embed", "--dataset", ref])
    _one_line_error(result, 2, "bad dataset reference")


def test_prefixes_and_names_still_resolve(toy):
    toy = toy[0]
    with pytest.raises(NotFoundError):
        toy.ws.resolve("dataset", "")
    assert toy.ws.resolve("dataset", toy.dataset[:5]) == toy.dataset
    toy.ws.set_alias("dataset", "my-data_1.0", toy.dataset)
    assert toy.ws.resolve("dataset", "my-data_1.0") == toy.dataset


# 2. Damaged manifests and alias tables.


@pytest.mark.parametrize(
    "text, problem",
    [("{not json", "damaged"), ("[]", "JSON list"), ('{"kind": "dataset"}', "'id'")],
)
def test_corrupt_manifest_names_the_file_and_the_fix(toy, text, problem):
    toy = toy[0]
    folder = toy.ws.path("dataset", toy.dataset)
    (folder / MANIFEST).write_text(text)
    for call in (lambda: toy.ws.manifests("dataset"), lambda: toy.ws.resolve("dataset", "latest")):
        with pytest.raises(InputDataError) as info:
            call()
        message = str(info.value)
        assert str(folder / MANIFEST) in message and problem in message
        assert f"delete {folder} and rerun" in message and "\n" not in message


def test_cli_corrupt_manifest_is_one_line(toy):
    toy = toy[0]
    (toy.ws.path("dataset", toy.dataset) / MANIFEST).write_text("[]")
    result = runner.invoke(app, ["--workspace", str(toy.ws.root), "embed"])
    _one_line_error(result, 4, MANIFEST, "damaged")


@pytest.mark.parametrize("text", ["{not json", "[1]", '{"dataset": {"d": 5}}', '{"dataset": 1}'])
def test_corrupt_alias_table_names_the_file(toy, text):
    toy = toy[0]
    (toy.ws.root / ALIASES).write_text(text)
    with pytest.raises(InputDataError, match=r"aliases\.json is damaged.*delete it"):
        toy.ws.resolve("dataset", "anything")


def test_alias_pointing_outside_the_kind_is_damaged(toy):
    toy = toy[0]
    (toy.ws.root / ALIASES).write_text(json.dumps({"dataset": {"d": "../../etc"}}))
    with pytest.raises(InputDataError, match=r"aliases\.json"):
        toy.ws.resolve("dataset", "d")


# 3. Unreadable results tables.


@pytest.mark.parametrize("keep", [0, 300])
def test_unreadable_results_table_names_the_file(toy, keep):
    toy, run_id = toy
    evaluate_run(toy.ws, run_id, grid=CLEAN_ONLY)
    path = res.table_path(toy.ws, "metrics")
    path.write_bytes(path.read_bytes()[:keep])
    for call in (lambda: res.read_table(toy.ws, "metrics"), lambda: res.connect(toy.ws)):
        with pytest.raises(InputDataError, match=r"metrics\.parquet is damaged.*move it away"):
            call()
    with pytest.raises(InputDataError, match=r"metrics\.parquet"):
        evaluate_run(toy.ws, run_id, grid=CLEAN_ONLY)
    result = runner.invoke(app, ["--workspace", str(toy.ws.root), "query", "select 1"])
    _one_line_error(result, 4, str(path))


# 4. A damaged embedding cache.


def _image_dir(toy: Toy) -> Path:
    return toy.ws.path(cache.KIND, toy.embeddings)


@pytest.mark.parametrize(
    "damage, needle",
    [
        (lambda p: p.write_bytes(p.read_bytes()[:200]), "mmap length"),
        (lambda p: p.unlink(), "missing"),
        (lambda p: p.write_bytes(b"garbage"), "damaged"),
    ],
)
def test_damaged_image_array_stops_training_with_the_fix(toy, damage, needle):
    toy = toy[0]
    path = _image_dir(toy) / cache.image_file("train")
    damage(path)
    with pytest.raises(InputDataError) as info:
        _train(toy, seed=1)
    message = str(info.value)
    assert str(path) in message and needle in message
    assert f"delete {_image_dir(toy)} and rerun" in message


def test_damaged_text_array_and_index(toy):
    toy = toy[0]
    text = toy.ws.path(cache.KIND, toy.text) / cache.TEXT_FILE
    text.write_bytes(b"garbage that is no .npy")
    with pytest.raises(InputDataError, match=r"text\.npy is damaged.*pickled"):
        readers.load_text_embeddings(toy.ws, toy.text)
    np.save(text, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputDataError, match=r"text\.npy is damaged.*Python objects"):
        readers.load_text_embeddings(toy.ws, toy.text)
    np.save(text, np.zeros(3, np.float16))
    with pytest.raises(InputDataError, match="1-D array"):
        readers.load_text_embeddings(toy.ws, toy.text)
    index = _image_dir(toy) / cache.index_file("train")
    index.write_bytes(b"not parquet at all")
    with pytest.raises(InputDataError, match=r"train\.parquet is damaged"):
        readers.load_index(toy.ws, toy.embeddings, "train")


# 5. Damaged run files.


@pytest.mark.parametrize("text", ["{}", "[]", '{"inputs": {"dataset": "x"}, "config": {}}'])
def test_damaged_run_config_is_an_input_error(toy, text):
    toy, run_id = toy
    path = toy.ws.path(runs.KIND, run_id) / runs.CONFIG_FILE
    path.write_text(text)
    with pytest.raises(InputDataError, match=f"{runs.CONFIG_FILE} is damaged.*delete"):
        evaluate_run(toy.ws, run_id, grid=CLEAN_ONLY)


def test_garbage_run_metrics_is_an_input_error(toy):
    toy, run_id = toy
    path = toy.ws.path(runs.KIND, run_id) / runs.METRICS_FILE
    path.write_bytes(b"garbage")
    with pytest.raises(InputDataError, match=f"{runs.METRICS_FILE} is damaged"):
        evaluate_run(toy.ws, run_id, grid=CLEAN_ONLY)


# 6. Thread counts.


@pytest.mark.parametrize("threads", [0, -3])
def test_threads_below_one_are_refused(threads):
    with pytest.raises(UsageError, match="--threads must be >= 1"):
        preset_config("demo", num_threads=threads)
    with pytest.raises(UsageError, match="--threads must be >= 1"):
        drive_config("demo", num_threads=threads)


def test_cli_negative_threads_is_one_line(tmp_path):
    args = ["--workspace", str(tmp_path), "train", "--preset", "demo", "--stage", "dcg"]
    _one_line_error(runner.invoke(app, [*args, "--threads", "-3"]), 2, "--threads")


# 7. Names are checked before any work.


@pytest.mark.parametrize("name", ["", "latest", "../x", "a b\\c*?", ".hidden", "a/b", "x\n"])
def test_check_name_refuses_non_names(name):
    with pytest.raises(UsageError, match="bad name"):
        check_name(name)


def test_check_name_accepts_names():
    for name in ("demo", "base-0.1", "run_2", "0abc"):
        check_name(name)


@pytest.mark.parametrize("name", ["", "../x"])
def test_bad_name_fails_before_training(toy, name):
    toy = toy[0]
    before = [m.id for m in toy.ws.manifests(runs.KIND)]
    with pytest.raises(UsageError, match="bad name"):
        train_dcg(
            toy.ws,
            embeddings=toy.embeddings,
            concepts=toy.concepts,
            config=_config(seed=5),
            name=name,
        )
    assert [m.id for m in toy.ws.manifests(runs.KIND)] == before


@pytest.mark.parametrize("name", ["", "a b\\c*?"])
def test_bad_name_fails_before_perturbing_or_embedding(toy, name):
    toy = toy[0]
    before = [m.id for m in toy.ws.manifests("concepts")]
    with pytest.raises(UsageError, match="bad name"):
        perturb_sets(toy.ws, source=toy.concepts, rate=0.1, name=name)
    assert [m.id for m in toy.ws.manifests("concepts")] == before
    with pytest.raises(UsageError, match="bad name"):
        embed.embed(toy.ws, dataset="/etc", name=name)
