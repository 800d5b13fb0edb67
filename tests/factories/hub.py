"""A small fake Hugging Face Hub on 127.0.0.1 for tests: repo info, tree listing and downloads.

It answers the requests huggingface_hub 2.x makes, as the real Hub does:
- `GET /api/datasets/{repo}[/revision/{rev}]`: repo info with the commit `sha` and `siblings`;
- `GET /api/datasets/{repo}/tree/{rev}[/{path}]?recursive=true`: files (`oid`, `size`, `lfs`)
  and folders;
- `HEAD|GET /datasets/{repo}/resolve/{rev}/{path}`: `X-Repo-Commit`, `ETag`; an LFS file (every
  `.zip`) answers 302 to `/lfs/{sha256}` with `X-Linked-Etag`/`X-Linked-Size`, like the Hub's CDN
  redirect; other files are served in place;
- `HEAD|GET /lfs/{sha256}`: the bytes, with `Range` support (206, `Content-Range`).
Errors carry `X-Error-Code` (RepoNotFound, RevisionNotFound, EntryNotFound) as the Hub's do.

Start it with `with serve_hub({"main": {...}, "old": {...}}) as hub:` and pass `hub.endpoint` as
`endpoint=` (or set HF_ENDPOINT to it); `hub.requests` records every request, and `drop_after`
and `tamper` inject a broken connection or wrong bytes into the next file download.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import socket
import threading
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import parse_qs, unquote, urlsplit

import numpy as np

REPO_ID = "commaai/comma2k19"
LFS_SUFFIX = ".zip"


def git_blob_id(data: bytes) -> str:
    """The git object id of a file, which the Hub reports as `oid` for files not in LFS."""
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def commit_sha(name: str) -> str:
    """A stable fake 40-hex commit sha for a branch name."""
    return hashlib.sha1(f"commit {name}".encode()).hexdigest()


@dataclass
class Request:
    """One request the server answered."""

    method: str
    path: str
    range: str | None


@dataclass
class FakeHub:
    """The served repo: branch name -> {repo path: bytes}; each branch gets its own commit sha."""

    repo_id: str
    branches: dict[str, dict[str, bytes]]
    endpoint: str = ""
    requests: list[Request] = field(default_factory=list)
    drop_after: int | None = None
    tamper: bool = False

    def sha(self, branch: str) -> str:
        return commit_sha(branch)

    def files_at(self, revision: str) -> tuple[str, dict[str, bytes]] | None:
        """(commit sha, files) for a branch name or a commit sha, None if unknown."""
        for branch, files in self.branches.items():
            if revision in (branch, commit_sha(branch)):
                return commit_sha(branch), files
        return None

    def blob(self, sha256: str) -> bytes | None:
        for files in self.branches.values():
            for data in files.values():
                if hashlib.sha256(data).hexdigest() == sha256:
                    return data
        return None

    def file_gets(self) -> list[Request]:
        """The GET requests that transferred file bytes."""
        return [r for r in self.requests if r.method == "GET" and r.path.startswith("/lfs/")]


def _tree_entry(path: str, data: bytes) -> dict:
    entry = {"type": "file", "path": path, "size": len(data), "oid": git_blob_id(data)}
    if path.endswith(LFS_SUFFIX):
        sha256 = hashlib.sha256(data).hexdigest()
        entry["lfs"] = {"oid": sha256, "size": len(data), "pointerSize": 134}
    return entry


def _tree(files: dict[str, bytes], under: str, recursive: bool) -> list[dict]:
    """Files and folders under a path, as the Hub's tree endpoint lists them."""
    prefix = f"{under}/" if under else ""
    entries: dict[str, dict] = {}
    for path, data in sorted(files.items()):
        if not path.startswith(prefix):
            continue
        parts = path[len(prefix) :].split("/")
        for depth in range(1, len(parts)):
            folder = prefix + "/".join(parts[:depth])
            if recursive or depth == 1:
                entries.setdefault(folder, {"type": "directory", "path": folder, "oid": "0" * 40})
        if recursive or len(parts) == 1:
            entries[path] = _tree_entry(path, data)
    return list(entries.values())


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = 10
    hub: FakeHub

    def log_message(self, format: str, *args: object) -> None:
        return None

    def do_HEAD(self) -> None:
        self._answer(body=False)

    def do_GET(self) -> None:
        self._answer(body=True)

    def _answer(self, body: bool) -> None:
        url = urlsplit(self.path)
        self.hub.requests.append(Request(self.command, url.path, self.headers.get("Range")))
        parts = [unquote(p) for p in url.path.strip("/").split("/")]
        if parts[:2] == ["api", "datasets"] and len(parts) >= 4:
            self._api("/".join(parts[2:4]), parts[4:], parse_qs(url.query), body)
        elif parts[:1] == ["datasets"] and len(parts) >= 6 and parts[3] == "resolve":
            self._resolve("/".join(parts[1:3]), parts[4], "/".join(parts[5:]), body)
        elif parts[:1] == ["lfs"] and len(parts) == 2:
            self._lfs(parts[1], body)
        else:
            self._send(404, {"error": "not found"}, body)

    def _api(self, repo_id: str, rest: list[str], query: dict, body: bool) -> None:
        if repo_id != self.hub.repo_id:
            self._send(
                404, {"error": "Repository not found"}, body, {"X-Error-Code": "RepoNotFound"}
            )
            return
        kind, revision = (rest[0], rest[1]) if len(rest) >= 2 else ("revision", "main")
        found = self.hub.files_at(revision)
        if found is None or kind not in ("revision", "tree"):
            code = "RevisionNotFound" if found is None else "EntryNotFound"
            self._send(404, {"error": f"{revision} not found"}, body, {"X-Error-Code": code})
            return
        sha, files = found
        if kind == "revision":
            siblings = [{"rfilename": path} for path in sorted(files)]
            info = {"_id": sha[:24], "id": repo_id, "sha": sha, "private": False}
            self._send(200, {**info, "siblings": siblings}, body)
            return
        recursive = query.get("recursive", ["false"])[0].lower() == "true"
        self._send(200, _tree(files, "/".join(rest[2:]), recursive), body)

    def _resolve(self, repo_id: str, revision: str, path: str, body: bool) -> None:
        found = self.hub.files_at(revision) if repo_id == self.hub.repo_id else None
        if found is None:
            code = "RevisionNotFound" if repo_id == self.hub.repo_id else "RepoNotFound"
            self._send(404, {"error": "not found"}, body, {"X-Error-Code": code})
            return
        sha, files = found
        headers = {"X-Repo-Commit": sha}
        if path not in files:
            self._send(
                404,
                {"error": "Entry not found"},
                body,
                {**headers, "X-Error-Code": "EntryNotFound"},
            )
            return
        data = files[path]
        if path.endswith(LFS_SUFFIX):
            sha256 = hashlib.sha256(data).hexdigest()
            headers |= {
                "Location": f"/lfs/{sha256}",
                "ETag": f'"{git_blob_id(data)}"',
                "X-Linked-Etag": f'"{sha256}"',
                "X-Linked-Size": str(len(data)),
            }
            self._send_bytes(302, b"", body, headers)
            return
        self._serve(data, f'"{git_blob_id(data)}"', body, headers)

    def _lfs(self, sha256: str, body: bool) -> None:
        data = self.hub.blob(sha256)
        if data is None:
            self._send(404, {"error": "no such object"}, body)
            return
        self._serve(data, f'"{sha256}"', body, {})

    def _serve(self, data: bytes, etag: str, body: bool, headers: dict[str, str]) -> None:
        """The file, or the byte range asked for, with the headers huggingface_hub reads."""
        headers = {**headers, "ETag": etag, "Accept-Ranges": "bytes"}
        start, status = 0, 200
        wanted = self.headers.get("Range")
        if wanted and wanted.startswith("bytes="):
            start = int(wanted[len("bytes=") :].split("-")[0])
            if start >= len(data):
                self._send_bytes(416, b"", body, {"Content-Range": f"bytes */{len(data)}"})
                return
            status = 206
            headers["Content-Range"] = f"bytes {start}-{len(data) - 1}/{len(data)}"
        payload = data[start:]
        if body and self.hub.tamper:
            payload = bytes(b ^ 0xFF for b in payload)
        if body and self.hub.drop_after is not None:
            cut, self.hub.drop_after = self.hub.drop_after, None
            self._send_head(status, len(payload), headers)
            self.wfile.write(payload[:cut])
            self.wfile.flush()
            self.close_connection = True
            return
        self._send_bytes(status, payload, body, headers)

    def _send(self, status: int, obj: object, body: bool, headers: dict | None = None) -> None:
        data = json.dumps(obj).encode()
        self._send_bytes(
            status, data, body, {"Content-Type": "application/json", **(headers or {})}
        )

    def _send_head(self, status: int, length: int, headers: dict[str, str]) -> None:
        self.send_response(status)
        for name, value in headers.items():
            self.send_header(name, value)
        self.send_header("Content-Length", str(length))
        self.end_headers()

    def _send_bytes(self, status: int, data: bytes, body: bool, headers: dict[str, str]) -> None:
        self._send_head(status, len(data), headers)
        if body:
            self.wfile.write(data)


@contextlib.contextmanager
def serve_hub(branches: dict[str, dict[str, bytes]], repo_id: str = REPO_ID) -> Iterator[FakeHub]:
    """Run a FakeHub on 127.0.0.1 (a free port) for the duration of the block."""
    hub = FakeHub(repo_id=repo_id, branches=branches)
    handler = type("Handler", (_Handler,), {"hub": hub})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    server.block_on_close = False
    hub.endpoint = f"http://127.0.0.1:{server.server_address[1]}"
    thread = threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield hub
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def closed_endpoint() -> str:
    """An http URL on 127.0.0.1 where nothing listens: a hub that cannot be reached."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def _npy(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def tiny_chunk_zip(chunk: int, segments: int = 2) -> bytes:
    """A small Chunk_N.zip in the Comma2k19 layout: a few npy arrays per segment, no video."""
    route = "b0c9d2329ad1606b|2018-07-27--06-03-57"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as archive:
        for segment in range(segments):
            folder = f"Chunk_{chunk}/{route}/{segment}"
            times = np.arange(20, dtype=np.float64) * 0.05 + segment * 60.0
            archive.writestr(f"{folder}/global_pose/frame_times", _npy(times))
            archive.writestr(f"{folder}/processed_log/CAN/speed/t", _npy(times))
            archive.writestr(f"{folder}/processed_log/CAN/speed/value", _npy(times[:, None]))
    return buf.getvalue()
