"""A fake Hugging Face Hub on 127.0.0.1 that takes uploads: the endpoints `pipeline publish` uses.

It answers as the Hub does for huggingface_hub 2.x's create_repo, create_branch, repo_info and
upload_folder (preupload, then one NDJSON commit with base64 file contents):
- `POST /api/repos/create` (409 when the repo exists, which exist_ok accepts);
- `POST /api/validate-yaml`: a README's front matter must parse as a YAML mapping;
- `POST /api/{type}s/{repo}/branch/{name}`;
- `GET /api/{type}s/{repo}[/revision/{rev}]`: the head commit `sha` and `siblings`;
- `POST /api/{type}s/{repo}/preupload/{rev}`: every file "regular", with the stored file's
  git `oid` so unchanged files are skipped client-side;
- `POST /api/{type}s/{repo}/commit/{rev}`: stores the files and answers a new commit id.
Every request must carry `Authorization: Bearer <token>` (else 401). `hub.repos` holds
(type, repo) -> {"private", "commits": [sha...], "files": {path: bytes}}.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler
from urllib.parse import unquote, urlsplit

import yaml

from tests.factories.hub import git_blob_id, serve_on_loopback

TOKEN = "hf_fake_token_for_tests"


@dataclass
class UploadHub:
    """What the fake hub holds and saw."""

    endpoint: str = ""
    repos: dict[tuple[str, str], dict] = field(default_factory=dict)
    requests: list[tuple[str, str]] = field(default_factory=list)


class _Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"
    timeout = 10
    hub: UploadHub

    def log_message(self, format: str, *args: object) -> None:
        return None

    def do_GET(self) -> None:
        self._route()

    def do_POST(self) -> None:
        self._route()

    def _route(self) -> None:
        url = urlsplit(self.path)
        self.hub.requests.append((self.command, url.path))
        length = int(self.headers.get("Content-Length") or 0)
        body = self.rfile.read(length) if length else b""
        if self.headers.get("Authorization") != f"Bearer {TOKEN}":
            self._send(401, {"error": "Invalid credentials"})
            return
        parts = [unquote(p) for p in url.path.strip("/").split("/")]
        if parts == ["api", "repos", "create"]:
            self._create(json.loads(body))
        elif parts == ["api", "validate-yaml"]:
            self._validate(json.loads(body)["content"])
        elif parts[:1] == ["api"] and len(parts) >= 4:
            action = parts[4] if len(parts) > 4 else "revision"
            kind, repo = parts[1].rstrip("s"), "/".join(parts[2:4])
            self._repo_action(kind, repo, action, body)
        else:
            self._send(404, {"error": f"not found: {url.path}"})

    def _validate(self, content: str) -> None:
        """Front matter, where a README has one, must be a YAML mapping (as the Hub checks)."""
        if not content.startswith("---"):
            self._send(200, {"errors": [], "warnings": [{"message": "empty metadata"}]})
            return
        try:
            header = yaml.safe_load(content.split("---")[1])
        except yaml.YAMLError as exc:
            header = f"{exc}"
        ok = isinstance(header, dict)
        self._send(200 if ok else 400, {"errors": [] if ok else [str(header)], "warnings": []})

    def _create(self, payload: dict) -> None:
        kind = payload.get("type") or "model"
        repo = f"{payload['organization']}/{payload['name']}"
        prefix = "" if kind == "model" else f"{kind}s/"
        answer = {"url": f"{self.hub.endpoint}/{prefix}{repo}", "name": repo}
        if (kind, repo) in self.hub.repos:
            self._send(409, {"error": "You already created this repo", **answer})
            return
        first = hashlib.sha1(f"{kind}/{repo}".encode()).hexdigest()
        self.hub.repos[(kind, repo)] = {
            "private": payload.get("visibility") == "private" or bool(payload.get("private")),
            "commits": [first],
            "files": {},
        }
        self._send(200, answer)

    def _repo_action(self, kind: str, repo: str, action: str, body: bytes) -> None:
        found = self.hub.repos.get((kind, repo))
        if found is None:
            self._send(404, {"error": "Repository not found"}, {"X-Error-Code": "RepoNotFound"})
        elif action == "revision":
            siblings = [{"rfilename": p} for p in sorted(found["files"])]
            sha = found["commits"][-1]
            self._send(
                200, {"id": repo, "sha": sha, "private": found["private"], "siblings": siblings}
            )
        elif action == "branch":
            self._send(200, {})
        elif action == "preupload":
            files = [
                {
                    "path": f["path"],
                    "uploadMode": "regular",
                    "shouldIgnore": False,
                    "oid": git_blob_id(found["files"][f["path"]])
                    if f["path"] in found["files"]
                    else None,
                }
                for f in json.loads(body)["files"]
            ]
            self._send(200, {"files": files, "commitOid": found["commits"][-1]})
        elif action == "commit":
            self._commit(kind, repo, found, body)
        else:
            self._send(404, {"error": f"unknown action {action}"})

    def _commit(self, kind: str, repo: str, found: dict, body: bytes) -> None:
        for line in body.splitlines():
            item = json.loads(line)
            if item["key"] == "file":
                value = item["value"]
                found["files"][value["path"]] = base64.b64decode(value["content"])
        sha = hashlib.sha1(body + found["commits"][-1].encode()).hexdigest()
        found["commits"].append(sha)
        prefix = "" if kind == "model" else f"{kind}s/"
        url = f"{self.hub.endpoint}/{prefix}{repo}/commit/{sha}"
        self._send(200, {"commitUrl": url, "commitOid": sha, "pullRequestUrl": None})

    def _send(self, status: int, obj: object, headers: dict | None = None) -> None:
        data = json.dumps(obj).encode()
        self.send_response(status)
        for name, value in {"Content-Type": "application/json", **(headers or {})}.items():
            self.send_header(name, value)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)


@contextlib.contextmanager
def serve_upload_hub() -> Iterator[UploadHub]:
    """Run an UploadHub on 127.0.0.1 (a free port) for the duration of the block."""
    hub = UploadHub()
    with serve_on_loopback(type("Handler", (_Handler,), {"hub": hub})) as endpoint:
        hub.endpoint = endpoint
        yield hub
