"""Workspace: content ids, manifests with hashes, atomic publish, locks, aliases, resolve."""

import json
import threading
from types import SimpleNamespace

import pytest

from pipeline.core.errors import LockedError, NotFoundError, UsageError
from pipeline.core.workspace import Workspace, artifact_id, canonical_json, file_lock


def test_ids_come_from_canonical_json():
    a = artifact_id("dataset", {"x": 1, "y": [1, 2]}, {"b": 2, "a": 1}, 1)
    b = artifact_id("dataset", {"y": [1, 2], "x": 1}, {"a": 1, "b": 2}, 1)
    assert a == b and len(a) == 16
    assert artifact_id("dataset", {"x": 1, "y": [1, 2]}, {"a": 1, "b": 2}, 2) != a
    assert artifact_id("run", {"x": 1, "y": [1, 2]}, {"a": 1, "b": 2}, 1) != a
    assert canonical_json({"b": 1, "a": "é"}) == '{"a":"é","b":1}'


def _publish(ws: Workspace, artefact: str, content: str = "hello") -> None:
    with ws.publishing(
        "dataset", artefact, inputs={"i": 1}, parameters={"p": 2}, schema_version=3
    ) as (staging, manifest):
        (staging / "sub").mkdir(exist_ok=True)
        (staging / "sub" / "f.txt").write_text(content)
        manifest.extra = {"note": "x"}


def test_publish_writes_manifest_with_hashes_and_renames(tmp_path):
    ws = Workspace(tmp_path)
    _publish(ws, "abc")
    manifest = ws.manifest("dataset", "abc")
    assert manifest.files["sub/f.txt"]["size"] == 5
    assert len(manifest.files["sub/f.txt"]["sha256"]) == 64
    assert manifest.inputs == {"i": 1} and manifest.schema_version == 3
    assert manifest.extra == {"note": "x"} and "numpy" in manifest.packages
    assert not ws.staging_path("dataset", "abc").exists()
    assert json.loads((ws.path("dataset", "abc") / "manifest.json").read_text())["id"] == "abc"


def test_crash_leaves_no_artefact_but_keeps_staging_for_resume(tmp_path):
    ws = Workspace(tmp_path)
    with (
        pytest.raises(RuntimeError),
        ws.publishing("dataset", "abc", inputs={}, parameters={}, schema_version=1) as (staging, _),
    ):
        (staging / "done-piece").write_text("1")
        raise RuntimeError("interrupted")
    assert not ws.exists("dataset", "abc")
    assert (ws.staging_path("dataset", "abc") / "done-piece").read_text() == "1"
    with ws.publishing("dataset", "abc", inputs={}, parameters={}, schema_version=1) as (s, _):
        assert (s / "done-piece").exists()
    assert ws.exists("dataset", "abc")


def test_lock_refuses_a_second_writer(tmp_path):
    ws = Workspace(tmp_path)
    lock = tmp_path / ".locks" / "dataset-abc.lock"
    with file_lock(lock, "dataset abc"), pytest.raises(LockedError, match="another run"):
        _publish(ws, "abc")
    _publish(ws, "abc")
    assert ws.exists("dataset", "abc")


def test_resolve_ids_prefixes_aliases_latest(tmp_path):
    ws = Workspace(tmp_path)
    with pytest.raises(NotFoundError):
        ws.resolve("dataset", "latest")
    _publish(ws, "aaa111")
    _publish(ws, "aab222")
    assert ws.resolve("dataset", "aaa111") == "aaa111"
    assert ws.resolve("dataset", "aab") == "aab222"
    assert ws.resolve("dataset", "latest") == "aab222"
    with pytest.raises(UsageError, match="ambiguous"):
        ws.resolve("dataset", "aa")
    ws.set_alias("dataset", "demo", "aaa111")
    assert ws.resolve("dataset", "demo") == "aaa111"
    with pytest.raises(NotFoundError):
        ws.resolve("dataset", "zzz")
    with pytest.raises(NotFoundError):
        ws.set_alias("dataset", "other", "nope")
    with pytest.raises(UsageError):
        ws.set_alias("dataset", "latest", "aaa111")
    with pytest.raises(UsageError, match="unknown artefact kind"):
        ws.kind_dir("bogus")


def test_a_waiting_writer_finds_the_artefact_published_and_keeps_it(tmp_path):
    """Concurrent runs that share a content-addressed cache: the second waits, then reuses."""
    ws = Workspace(tmp_path)
    errors: list[BaseException] = []

    def second_writer() -> None:
        try:
            with ws.publishing(
                "dataset", "abc", inputs={}, parameters={}, schema_version=1, wait=True
            ) as (staging, _):
                (staging / "f.txt").write_text("second")
        except BaseException as exc:  # handed to the main thread's assert
            errors.append(exc)

    with ws.publishing("dataset", "abc", inputs={}, parameters={}, schema_version=1) as (
        staging,
        _,
    ):
        waiter = threading.Thread(target=second_writer)
        waiter.start()
        waiter.join(timeout=0.5)
        assert waiter.is_alive()  # it waits for the lock instead of failing
        (staging / "f.txt").write_text("first")
    waiter.join(timeout=10)
    assert not waiter.is_alive() and not errors
    assert (ws.path("dataset", "abc") / "f.txt").read_text() == "first"
    assert not ws.staging_path("dataset", "abc").exists()


def test_a_split_encoded_by_another_run_while_waiting_is_not_encoded_again(tmp_path, monkeypatch):
    from training.evaluate import reencode

    calls = []
    monkeypatch.setattr(reencode, "encode_split", lambda *args, **kwargs: calls.append(args))
    monkeypatch.setattr(reencode, "dataset_path", lambda ws, inputs: tmp_path / "dataset")
    ws = Workspace(tmp_path / "ws")
    inputs = SimpleNamespace(dataset="d" * 16)
    params = {"clip": {"name": "tiny"}, "sigma": 0.01, "draw_seed": 0}
    key = {"dataset": inputs.dataset, "split": "test"}
    artefact = artifact_id(reencode.KIND, key, params, reencode.SCHEMA_VERSION)
    found: list = []
    with ws.publishing(
        reencode.KIND,
        artefact,
        inputs=key,
        parameters=params,
        schema_version=reencode.SCHEMA_VERSION,
    ):
        waiter = threading.Thread(
            target=lambda: found.append(reencode.encoded_split(ws, inputs, None, "test", params))
        )
        waiter.start()
        waiter.join(timeout=0.5)
        assert waiter.is_alive()
    waiter.join(timeout=10)
    assert found == [ws.path(reencode.KIND, artefact)] and calls == []
