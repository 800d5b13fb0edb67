"""Concept generation: the seeded template generator, the clean-up, and the LLM path."""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from concept_sets.cleanup import clean_statements
from concept_sets.generate import generate_set
from concept_sets.layout import KIND, TEMPLATE
from concept_sets.llm import as_statement, completions_url
from concept_sets.registry import load_set
from pipeline.core.errors import InputDataError, OfflineError, UsageError
from pipeline.core.workspace import Workspace

LLM_REPLY = "\n".join(
    [
        "Here are the concepts:",
        "1. A photo of fog on the highway.",
        "2. a photo of fog on the highway",
        "",
        "- wet road at night",
        "* a photo of the fog on the highway",
        "3) a photo of " + "very " * 40 + "long statement",
        "4. a photo of a truck overtaking on the left",
    ]
)


@pytest.fixture
def ws(tmp_path):
    return Workspace(tmp_path / "ws")


@pytest.fixture
def llm_server():
    """A chat-completions endpoint on 127.0.0.1 that records requests and answers from `reply`."""
    state = {"requests": [], "status": 200, "body": None}

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self):
            length = int(self.headers["Content-Length"])
            state["requests"].append(
                {
                    "path": self.path,
                    "auth": self.headers.get("Authorization"),
                    "json": json.loads(self.rfile.read(length)),
                }
            )
            answer = {"choices": [{"message": {"role": "assistant", "content": LLM_REPLY}}]}
            body = state["body"] or json.dumps(answer).encode()
            self.send_response(state["status"])
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body) + state.get("missing", 0)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args):
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    state["url"] = f"http://127.0.0.1:{server.server_port}/v1"
    yield state
    server.shutdown()
    server.server_close()


def test_clean_up_strips_and_drops_with_reasons():
    items = [
        ("  a photo of a car  ", {"n": 1}),
        ("", {"n": 2}),
        ("A photo of a CAR", {"n": 3}),
        ("a photo of the car", {"n": 4}),
        ("a photo of " + "x" * 200, {"n": 5}),
        ("a photo of fog", {"n": 6}),
        ("a photo of rain", {"n": 7}),
    ]
    cleaned = clean_statements(items, limit=2)
    assert cleaned.statements == ["a photo of a car", "a photo of fog"]
    assert cleaned.origins == [{"n": 1}, {"n": 6}]
    reasons = {d["n"]: d["reason"] for d in cleaned.dropped_records()}
    assert reasons[2] == "blank"
    assert reasons[3] == "duplicate of kept statement 1"
    assert reasons[4].startswith("near-duplicate of kept statement 1 (overlap 1.00)")
    assert reasons[5].startswith("over the length limit")
    assert 7 not in reasons  # the limit was reached before it


def test_template_generator_is_seeded_and_exact(ws):
    first = generate_set(ws, count=60, seed=3)
    again = generate_set(ws, count=60, seed=3)
    other = generate_set(ws, count=60, seed=4)
    assert first.published.id == again.published.id != other.published.id
    concept_set = load_set(ws, first.published.id)
    assert len(concept_set.statements) == 60 and first.generator == "templates"
    assert all(s.startswith(TEMPLATE + " ") for s in concept_set.statements)
    assert " a expressway" not in " ".join(concept_set.statements)
    assert concept_set.manifest.extra["parameters"]["seed"] == 3
    assert "template" in concept_set.manifest.extra["provenance"][0]
    assert concept_set.manifest.extra["dropped"] == first.dropped


def test_template_generator_refuses_impossible_counts(ws):
    with pytest.raises(UsageError, match="at least 1"):
        generate_set(ws, count=0)
    with pytest.raises(UsageError, match="make only"):
        generate_set(ws, count=100_000)
    with pytest.raises(UsageError, match="together"):
        generate_set(ws, llm_url="http://127.0.0.1:9/v1")


def test_reply_lines_become_template_statements():
    assert as_statement("1. A photo of fog.") == "a photo of fog"
    assert as_statement("- Wet road") == "a photo of wet road"
    assert as_statement('"a photo of trucks"') == "a photo of trucks"
    assert as_statement("   ") == ""
    assert completions_url("http://h/v1/") == "http://h/v1/chat/completions"
    assert completions_url("http://h/v1/chat/completions") == "http://h/v1/chat/completions"


def test_llm_path_cleans_the_reply_and_records_it(ws, llm_server, monkeypatch):
    monkeypatch.setenv("TEST_LLM_KEY", "sekret")
    result = generate_set(
        ws,
        count=10,
        seed=5,
        llm_url=llm_server["url"],
        llm_model="tiny-model",
        llm_key_env="TEST_LLM_KEY",
    )
    request = llm_server["requests"][0]
    assert request["path"] == "/v1/chat/completions" and request["auth"] == "Bearer sekret"
    assert request["json"]["model"] == "tiny-model" and request["json"]["seed"] == 5
    concept_set = load_set(ws, result.published.id)
    assert concept_set.statements == [
        "a photo of fog on the highway",
        "a photo of wet road at night",
        "a photo of a truck overtaking on the left",
    ]
    reasons = [d["reason"] for d in result.dropped]
    assert any(r.startswith("duplicate") for r in reasons)
    assert any(r.startswith("near-duplicate") for r in reasons)
    assert any(r.startswith("over the length limit") for r in reasons)
    assert "blank" in reasons
    extra = concept_set.manifest.extra
    assert extra["source"]["model"] == "tiny-model" and extra["source"]["key_env"] == "TEST_LLM_KEY"
    assert "sekret" not in json.dumps(extra)
    assert extra["provenance"][0] == {"llm_line": 2}
    assert extra["source"]["headers_skipped"] == ["Here are the concepts:"]


def test_llm_errors_are_one_line_project_errors(ws, llm_server):
    options = {"llm_url": llm_server["url"], "llm_model": "m", "llm_key_env": "NO_SUCH_KEY_ENV"}
    llm_server["body"] = b"not json"
    with pytest.raises(InputDataError, match="JSON"):
        generate_set(ws, **options)
    llm_server["body"] = b'{"choices": []}'
    with pytest.raises(InputDataError, match="not a chat completion"):
        generate_set(ws, **options)
    llm_server["status"], llm_server["body"] = 401, b"{}"
    with pytest.raises(UsageError, match="NO_SUCH_KEY_ENV"):
        generate_set(ws, **options)
    assert not ws.kind_dir(KIND).exists() or not ws.manifests(KIND)


def test_a_truncated_llm_answer_is_an_offline_error(ws, llm_server):
    llm_server["missing"] = 100  # Content-Length promises more than the body holds
    with pytest.raises(OfflineError, match=r"broken HTTP answer.*IncompleteRead"):
        generate_set(ws, llm_url=llm_server["url"], llm_model="m")


@pytest.mark.parametrize("url", ["notaurl", "ftp://host/v1", "http://"])
def test_an_llm_url_that_is_not_http_is_a_usage_error(ws, url):
    with pytest.raises(UsageError, match="not an http"):
        generate_set(ws, llm_url=url, llm_model="m")


def test_unreachable_llm_is_an_offline_error(ws):
    with pytest.raises(OfflineError, match="cannot reach"):
        generate_set(ws, llm_url="http://127.0.0.1:9/v1", llm_model="m")
