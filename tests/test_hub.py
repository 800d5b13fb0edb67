"""The hub source: chunk discovery at a pinned commit, resumable download, and its errors."""

from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from huggingface_hub import constants

from pipeline.comma2k19 import hub
from pipeline.comma2k19.hub import download_chunks, hub_store
from pipeline.core.errors import InputDataError, NotFoundError, OfflineError, UsageError
from pipeline.core.workspace import Workspace
from tests.factories.hub import REPO_ID, FakeHub, closed_endpoint, serve_hub, tiny_chunk_zip

NEW_ZIPS = {1: tiny_chunk_zip(1, segments=3), 2: tiny_chunk_zip(2)}
OLD_ZIP = tiny_chunk_zip(1, segments=1)
CHUNK_BYTES = 256  # the transfer block size, small so that a small file is several blocks
BRANCHES = {
    "main": {
        ".gitattributes": b"*.zip filter=lfs diff=lfs merge=lfs -text\n",
        "README.md": b"# comma2k19\n",
        "raw_data/Chunk_1.zip": NEW_ZIPS[1],
        "raw_data/Chunk_2.zip": NEW_ZIPS[2],
    },
    "old": {"README.md": b"# comma2k19\n", "Chunk_1.zip": OLD_ZIP},
}


@pytest.fixture(autouse=True)
def _no_real_hub(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("HF_ENDPOINT", raising=False)
    monkeypatch.setenv("HF_HUB_DISABLE_TELEMETRY", "1")


@pytest.fixture
def fake_hub() -> Iterator[FakeHub]:
    with serve_hub(BRANCHES) as served:
        yield served


@pytest.fixture
def ws(tmp_path: Path) -> Workspace:
    return Workspace(tmp_path / "ws")


def _partial_path(ws: Workspace, data: bytes) -> Path:
    folder = hub_store(ws, REPO_ID) / hub.BLOBS / hashlib.sha256(data).hexdigest()
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"Chunk_1.zip{hub.INCOMPLETE_SUFFIX}"


@pytest.mark.parametrize(
    ("branch", "filename", "data"),
    [("main", "raw_data/Chunk_1.zip", NEW_ZIPS[1]), ("old", "Chunk_1.zip", OLD_ZIP)],
)
def test_downloads_chunk_at_either_layout(
    fake_hub: FakeHub, ws: Workspace, branch: str, filename: str, data: bytes
) -> None:
    got = download_chunks(ws, chunks=[1], revision=branch, endpoint=fake_hub.endpoint)
    assert got.revision == fake_hub.sha(branch)
    assert got.requested_revision == branch
    assert got.files == {1: filename}
    assert got.zips[0].read_bytes() == data
    assert got.zips[0].is_relative_to(ws.root / "raw")
    with zipfile.ZipFile(got.zips[0]) as archive:
        assert all(name.startswith("Chunk_1/") for name in archive.namelist())
    # Every request after the revision lookup is pinned to the resolved commit.
    later = [
        r.path for r in fake_hub.requests if "/revision/" not in r.path and "/lfs/" not in r.path
    ]
    assert later and all(fake_hub.sha(branch) in path for path in later)


def test_default_revision_is_main_and_zips_follow_chunk_order(
    fake_hub: FakeHub, ws: Workspace
) -> None:
    got = download_chunks(ws, chunks=[2, 1, 2], endpoint=fake_hub.endpoint)
    assert got.revision == fake_hub.sha("main")
    assert list(got.files) == [1, 2]
    assert [z.read_bytes() for z in got.zips] == [NEW_ZIPS[1], NEW_ZIPS[2]]


def test_hf_endpoint_env_is_read_at_call_time(
    fake_hub: FakeHub, ws: Workspace, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HF_ENDPOINT", fake_hub.endpoint)
    got = download_chunks(ws, chunks=[1])
    assert got.zips[0].read_bytes() == NEW_ZIPS[1]
    assert len(fake_hub.file_gets()) == 1


def test_second_call_downloads_nothing(fake_hub: FakeHub, ws: Workspace) -> None:
    first = download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    assert len(fake_hub.file_gets()) == 1
    second = download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    assert second == first
    assert len(fake_hub.file_gets()) == 1


def test_interrupted_download_is_resumed_by_the_next_run(
    fake_hub: FakeHub, ws: Workspace, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(constants, "DOWNLOAD_CHUNK_SIZE", CHUNK_BYTES)
    calls = []

    def interrupt_on_third_block(bar: object, n: float | None = 1) -> None:
        calls.append(n)
        if len(calls) == 3:
            raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(hub._RichBytes, "update", interrupt_on_third_block)
        with pytest.raises(KeyboardInterrupt):
            download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    partial = _partial_path(ws, NEW_ZIPS[1])
    assert partial.stat().st_size == 2 * CHUNK_BYTES
    got = download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    assert [r.range for r in fake_hub.file_gets()] == [None, f"bytes={2 * CHUNK_BYTES}-"]
    assert got.zips[0].read_bytes() == NEW_ZIPS[1]
    assert not partial.exists()


def test_dropped_connection_is_resumed_with_a_range_request(
    fake_hub: FakeHub, ws: Workspace, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(constants, "DOWNLOAD_CHUNK_SIZE", CHUNK_BYTES)
    data = NEW_ZIPS[1]
    fake_hub.drop_after = len(data) // 2
    got = download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    ranges = [r.range for r in fake_hub.file_gets()]
    assert ranges[0] is None
    assert ranges[1] == f"bytes={len(data) // 2 // CHUNK_BYTES * CHUNK_BYTES}-"
    assert got.zips[0].read_bytes() == data


def test_resumed_file_that_fails_its_check_is_downloaded_again(
    fake_hub: FakeHub, ws: Workspace
) -> None:
    data = NEW_ZIPS[1]
    _partial_path(ws, data).write_bytes(b"\0" * (len(data) // 2))
    got = download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    assert [r.range for r in fake_hub.file_gets()] == [f"bytes={len(data) // 2}-", None]
    assert got.zips[0].read_bytes() == data


def test_download_that_does_not_match_the_hub_sha256_is_rejected(
    fake_hub: FakeHub, ws: Workspace
) -> None:
    fake_hub.tamper = True
    with pytest.raises(InputDataError, match="sha256") as err:
        download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    assert "\n" not in str(err.value)
    blobs = hub_store(ws, REPO_ID) / hub.BLOBS
    assert [p for p in blobs.rglob("*") if p.is_file()] == []


def test_missing_chunk_is_a_usage_error_naming_the_available_ones(
    fake_hub: FakeHub, ws: Workspace
) -> None:
    with pytest.raises(UsageError, match=r"no chunk 7; it has chunks 1, 2$"):
        download_chunks(ws, chunks=[1, 7], endpoint=fake_hub.endpoint)
    with pytest.raises(UsageError, match=r"no chunk 2; it has chunks 1$"):
        download_chunks(ws, chunks=[2], revision="old", endpoint=fake_hub.endpoint)
    assert fake_hub.file_gets() == []


@pytest.mark.parametrize("chunks", [[], [0], [1, -3]])
def test_bad_chunk_numbers_fail_before_any_request(
    fake_hub: FakeHub, ws: Workspace, chunks: list[int]
) -> None:
    with pytest.raises(UsageError, match="chunk"):
        download_chunks(ws, chunks=chunks, endpoint=fake_hub.endpoint)
    assert fake_hub.requests == []


def test_bad_repo_id_and_endpoint_fail_before_any_request(fake_hub: FakeHub, ws: Workspace) -> None:
    with pytest.raises(UsageError, match="repo id"):
        download_chunks(ws, chunks=[1], repo_id="not a repo", endpoint=fake_hub.endpoint)
    with pytest.raises(UsageError, match="endpoint"):
        download_chunks(ws, chunks=[1], endpoint="ftp://example.org")
    assert fake_hub.requests == []


def test_unknown_revision_and_repo_are_not_found(fake_hub: FakeHub, ws: Workspace) -> None:
    with pytest.raises(NotFoundError, match="no-such-branch"):
        download_chunks(ws, chunks=[1], revision="no-such-branch", endpoint=fake_hub.endpoint)
    with pytest.raises(NotFoundError, match="someone/else"):
        download_chunks(ws, chunks=[1], repo_id="someone/else", endpoint=fake_hub.endpoint)


def test_unreachable_hub_is_an_offline_error_naming_the_offline_sources(ws: Workspace) -> None:
    with pytest.raises(OfflineError) as err:
        download_chunks(ws, chunks=[1], endpoint=closed_endpoint())
    message = str(err.value)
    assert "--source synthetic" in message
    assert "--source zip PATH" in message
    assert "\n" not in message
    assert err.value.__cause__ is None
    assert err.value.__suppress_context__


def test_hf_hub_offline_mode_is_an_offline_error(
    fake_hub: FakeHub, ws: Workspace, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    with pytest.raises(OfflineError, match="--source synthetic"):
        download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    assert fake_hub.requests == []


def test_offline_rerun_reuses_finished_downloads_only(fake_hub: FakeHub, ws: Workspace) -> None:
    online = download_chunks(ws, chunks=[1], endpoint=fake_hub.endpoint)
    offline = closed_endpoint()
    assert download_chunks(ws, chunks=[1], endpoint=offline) == online
    pinned = download_chunks(ws, chunks=[1], revision=online.revision, endpoint=offline)
    assert pinned.zips == online.zips
    with pytest.raises(OfflineError, match="--source synthetic"):
        download_chunks(ws, chunks=[1, 2], endpoint=offline)
    with pytest.raises(OfflineError):
        download_chunks(ws, chunks=[1], revision="old", endpoint=offline)
