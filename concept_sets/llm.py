"""Concept statements from an LLM behind any OpenAI-compatible chat-completions endpoint.

The key, when the endpoint needs one, comes from an environment variable (never an option, so
it stays out of shell history and manifests). Requests ask for temperature 0 and pass the seed.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import logging
import os
import re
import urllib.error
import urllib.request
from dataclasses import dataclass

from concept_sets.layout import TEMPLATE
from concept_sets.text import TEMPLATE_RE
from pipeline.core.errors import InputDataError, OfflineError, UsageError

log = logging.getLogger(__name__)

DEFAULT_KEY_ENV = "OPENAI_API_KEY"
ENDPOINT = "chat/completions"
TIMEOUT_S = 120
SYSTEM_PROMPT = "You write short visual concept statements for a dash-camera driving model."
USER_PROMPT = (
    "List {count} distinct, short visual concepts that a forward-facing dash camera on a highway "
    "can show: road geometry and curvature, lane position and lane count, the lead vehicle, "
    "adjacent traffic, traffic density, speed, time of day, weather and visibility, road works, "
    "signs and barriers. One concept per line, each starting with '{template}'. "
    "No numbering and no explanations."
)
LIST_MARKER = re.compile(r"^\s*(?:[-*•]+|\(?\d+[.):]|\d+\s*-)\s*")
EDGE_PUNCTUATION = "\"'`“”‘’.,;: "


@dataclass(frozen=True)
class LlmReply:
    """The statements the model proposed with their reply line numbers, and the manifest record."""

    statements: list[tuple[str, int]]
    record: dict


def completions_url(url: str) -> str:
    """The chat-completions URL for a base URL (".../v1") or the full endpoint URL."""
    url = url.rstrip("/")
    scheme, _, rest = url.partition("://")
    if scheme.lower() not in ("http", "https") or not rest:
        raise UsageError(f"--llm-url {url!r} is not an http:// or https:// URL")
    return url if url.endswith(ENDPOINT) else f"{url}/{ENDPOINT}"


def is_header(line: str) -> bool:
    """True for a line that introduces a list ("Here are the concepts:") rather than being one."""
    return line.rstrip().endswith(":")


def as_statement(line: str) -> str:
    """One reply line as a template statement ('' for a line that holds none)."""
    text = LIST_MARKER.sub("", line).strip(EDGE_PUNCTUATION)
    if not text:
        return ""
    match = TEMPLATE_RE.match(text)
    if match:
        return TEMPLATE + text[match.end() :]
    return f"{TEMPLATE} {text[0].lower()}{text[1:]}"


def post_json(url: str, payload: dict, key_env: str) -> dict:
    """POST JSON and parse the answer, turning transport failures into project errors."""
    headers = {"Content-Type": "application/json"}
    key = os.environ.get(key_env)
    if key:
        headers["Authorization"] = f"Bearer {key}"
    request = urllib.request.Request(url, json.dumps(payload).encode(), headers, method="POST")
    try:
        with urllib.request.urlopen(request, timeout=TIMEOUT_S) as response:
            body = response.read()
    except urllib.error.HTTPError as exc:
        if exc.code in (401, 403):
            raise UsageError(
                f"the LLM endpoint {url} refused the request (HTTP {exc.code}); "
                f"put a valid key in ${key_env}"
            ) from None
        raise OfflineError(
            f"the LLM endpoint {url} answered HTTP {exc.code} {exc.reason}"
        ) from None
    except http.client.HTTPException as exc:
        raise OfflineError(
            f"the LLM endpoint {url} sent a broken HTTP answer ({type(exc).__name__}: {exc})"
        ) from None
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise OfflineError(
            f"cannot reach the LLM endpoint {url} ({reason}); check --llm-url, or leave it out "
            "to use the template generator"
        ) from None
    try:
        return json.loads(body)
    except ValueError:
        raise InputDataError(f"the LLM endpoint {url} did not answer with JSON") from None


def reply_text(answer: dict, url: str) -> str:
    """The message text of a chat-completions answer."""
    try:
        text = answer["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError):
        raise InputDataError(
            f"the answer of {url} is not a chat completion (no choices[0].message.content)"
        ) from None
    if not isinstance(text, str) or not text.strip():
        raise InputDataError(f"the LLM at {url} answered with no text")
    return text


def ask_llm(url: str, model: str, *, count: int, seed: int, key_env: str) -> LlmReply:
    """Ask the model for about `count` statements in the project's template."""
    endpoint = completions_url(url)
    prompt = USER_PROMPT.format(count=count, template=TEMPLATE)
    payload = {
        "model": model,
        "messages": [
            {"role": "system", "content": SYSTEM_PROMPT},
            {"role": "user", "content": prompt},
        ],
        "temperature": 0,
        "seed": seed,
    }
    log.info("asking %s at %s for %d concepts", model, endpoint, count)
    text = reply_text(post_json(endpoint, payload, key_env), endpoint)
    lines = text.splitlines()
    headers = [line.strip() for line in lines if is_header(line)]
    statements = [
        (as_statement(line), number)
        for number, line in enumerate(lines, start=1)
        if not is_header(line)
    ]
    record = {
        "url": endpoint,
        "model": model,
        "key_env": key_env,
        "prompt": prompt,
        "response_sha256": hashlib.sha256(text.encode()).hexdigest(),
        "response_lines": len(lines),
        "headers_skipped": headers,
    }
    return LlmReply(statements, record)
