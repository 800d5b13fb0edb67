"""Concept-set registry: content ids, base sets, names, loading, import/export, diff, filter."""

import json

import pytest

from concept_sets import SCHEMA_VERSION, load_statements, register_base_sets, resolve_set
from concept_sets.diff import diff_sets
from concept_sets.exchange import export_set, import_set
from concept_sets.filtering import filter_set
from concept_sets.layout import KIND, MAX_CHARS, STATEMENTS_FILE
from concept_sets.registry import list_sets, load_set, publish_set, set_id, statements_sha256
from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import Workspace, artifact_id

STATEMENTS = ["a photo of a car", "a photo of fog", "a photo of a truck at night"]


@pytest.fixture
def ws(tmp_path):
    return Workspace(tmp_path / "ws")


def write(tmp_path, name, data: bytes):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def test_id_is_the_content_hash_whatever_made_it(ws):
    first = publish_set(ws, STATEMENTS, operation="import", parameters={"file": "x"})
    again = publish_set(ws, list(STATEMENTS), operation="generate", parent="someone")
    assert not first.cache_hit and again.cache_hit and first.id == again.id
    expected = artifact_id(KIND, {}, {"statements_sha256": statements_sha256(STATEMENTS)}, 1)
    assert first.id == expected == set_id(STATEMENTS) and SCHEMA_VERSION == 1
    assert set_id(list(reversed(STATEMENTS))) != first.id
    manifest = ws.manifest(KIND, first.id)
    assert manifest.parameters == {"statements_sha256": statements_sha256(STATEMENTS)}
    assert manifest.extra["operation"] == "import" and manifest.extra["count"] == 3
    text = (ws.path(KIND, first.id) / STATEMENTS_FILE).read_text()
    assert text == "\n".join(STATEMENTS) + "\n"


def test_publish_refuses_broken_invariants(ws):
    for bad in ([], ["a photo of x", "A photo of X"], ["a  photo"], ["x" * (MAX_CHARS + 1)]):
        with pytest.raises(InputDataError):
            publish_set(ws, bad, operation="import")


def test_base_sets_register_once_under_their_names(ws):
    ids = register_base_sets(ws)
    assert set(ids) == {"highway", "quick"}
    assert register_base_sets(ws) == ids
    assert resolve_set(ws, "base") == resolve_set(ws, "highway") == ids["highway"]
    assert len(load_statements(ws)) >= 150 and len(load_statements(ws, "quick")) >= 20
    highway = load_set(ws, "highway")
    assert highway.operation == "shipped" and highway.names == ["highway"]
    assert highway.manifest.extra["provenance"][0] == {"source": "highway.txt", "line": 1}
    assert [s.id for s in list_sets(ws)] == [ids["highway"], ids["quick"]]


def test_names_resolve_and_shipped_names_are_reserved(ws):
    made = publish_set(ws, STATEMENTS, operation="import", name="mine")
    assert resolve_set(ws, "mine") == made.id == resolve_set(ws, made.id[:6])
    assert resolve_set(ws, "latest") == made.id
    for reserved in ("base", "highway", "quick"):
        with pytest.raises(UsageError, match="shipped"):
            publish_set(ws, STATEMENTS, operation="import", name=reserved)
    with pytest.raises(NotFoundError):
        resolve_set(ws, "nope")


def test_load_refuses_an_edited_statements_file(ws):
    made = publish_set(ws, STATEMENTS, operation="import")
    (ws.path(KIND, made.id) / STATEMENTS_FILE).write_text("a photo of something else\n")
    with pytest.raises(InputDataError, match="edited"):
        load_statements(ws, made.id)


def test_load_refuses_a_set_smaller_than_the_top_k(ws):
    made = publish_set(ws, STATEMENTS, operation="import")
    assert load_statements(ws, made.id, min_size=3) == STATEMENTS
    with pytest.raises(UsageError, match="fewer than the 5"):
        load_statements(ws, made.id, min_size=5)


def test_import_records_blank_lines_and_duplicates(ws, tmp_path):
    data = "\ufeffa photo of a car\r\n\n  a photo of   fog \nA photo of a CAR\na photo of fog\n"
    result = import_set(ws, write(tmp_path, "c.txt", data.encode()), name="mine")
    assert load_statements(ws, "mine") == ["a photo of a car", "a photo of fog"]
    assert result.warnings == [
        "line 2: blank, skipped",
        "line 4: repeats line 1, dropped",
        "line 5: repeats line 3, dropped",
    ]
    manifest = ws.manifest(KIND, result.published.id)
    assert manifest.extra["warnings"] == result.warnings
    assert [p["line"] for p in manifest.extra["provenance"]] == [1, 3]


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "no statements"),
        (b"\n \n\t\n", "no statements"),
        (b"a photo of a car\na photo of \xff fog\n", "line 2 is not UTF-8"),
        (b"a photo of a car\n" + b"x" * (MAX_CHARS + 1) + b"\n", "line 2"),
        (b"a photo of a \x07car\n", "control character"),
    ],
)
def test_import_rejects_bad_files_with_one_clear_line(ws, tmp_path, data, message):
    with pytest.raises(InputDataError, match=message):
        import_set(ws, write(tmp_path, "bad.txt", data))
    assert not ws.kind_dir(KIND).exists() or not ws.manifests(KIND)


def test_import_of_a_missing_file_is_not_found(ws, tmp_path):
    with pytest.raises(NotFoundError):
        import_set(ws, tmp_path / "absent.txt")


def test_export_round_trips(ws, tmp_path):
    made = publish_set(ws, STATEMENTS, operation="import")
    out = tmp_path / "out.txt"
    result = export_set(ws, made.id, output=out)
    assert result.text == out.read_text() == "\n".join(STATEMENTS) + "\n"
    assert import_set(Workspace(tmp_path / "other"), out).published.id == made.id


def test_diff_is_line_level_and_word_level(ws):
    a = publish_set(ws, STATEMENTS, operation="import").id
    b_lines = ["a photo of an auto", "a photo of fog", "a photo of a lorry", "a photo of rain"]
    b = publish_set(ws, b_lines, operation="import").id
    diff = diff_sets(ws, a, b)
    kinds = [(c.kind, c.line_a, c.line_b) for c in diff.changes]
    assert ("changed", 1, 1) in kinds and ("changed", 3, 3) in kinds and ("added", None, 4) in kinds
    first = next(c for c in diff.changes if c.line_a == 1)
    assert [(w.old, w.new) for w in first.words] == [("a car", "an auto")]
    assert diff.count("changed") == 2 and diff.count("added") == 1 and diff.count("removed") == 0


def test_filter_records_what_it_dropped_and_why(ws):
    statements = [
        "a photo of a car in the left lane",
        "a photo of the car in the left lane",
        "a photo of fog over a very long and winding mountain road",
        "a photo of rain",
    ]
    parent = publish_set(ws, statements, operation="import").id
    result = filter_set(ws, parent, max_chars=40, overlap=0.8, name="clean")
    assert load_statements(ws, "clean") == [statements[0], statements[3]]
    reasons = {d["parent_line"]: d["reason"] for d in result.dropped}
    assert reasons[2].startswith("near-duplicate of kept statement 1")
    assert reasons[3].startswith("over the length limit")
    manifest = ws.manifest(KIND, result.published.id)
    assert manifest.extra["parent"] == parent and manifest.extra["dropped"] == result.dropped
    assert [p["parent_line"] for p in manifest.extra["provenance"]] == [1, 4]
    assert json.dumps(manifest.extra)  # manifest-ready


def test_filter_rejects_bad_limits(ws):
    parent = publish_set(ws, STATEMENTS, operation="import").id
    with pytest.raises(UsageError):
        filter_set(ws, parent, overlap=1.5)
    with pytest.raises(UsageError):
        filter_set(ws, parent, max_chars=0)


def test_filter_can_judge_near_duplicates_by_clip_text_cosine(ws):
    import torch

    from pipeline.clip.models import load_clip

    statements = ["a photo of fog", "a photo of a red truck", "a photo of heavy rain at night"]
    with torch.inference_mode():
        vectors = load_clip("tiny").encode_texts(statements)
    cosine = (vectors @ vectors.T).numpy()
    pairs = {(i, j): float(cosine[i, j]) for i in range(3) for j in range(i)}
    (later, _), top = max(pairs.items(), key=lambda item: item[1])
    parent = publish_set(ws, statements, operation="import").id
    result = filter_set(ws, parent, overlap=top - 1e-4, clip="tiny")
    kept = load_statements(ws, result.published.id)
    assert kept == [s for i, s in enumerate(statements) if i != later]
    assert result.dropped[0]["parent_line"] == later + 1
    assert "near-duplicate" in result.dropped[0]["reason"]
    manifest = ws.manifest(KIND, result.published.id)
    assert manifest.extra["parameters"]["similarity"] == "clip_cosine:tiny"
