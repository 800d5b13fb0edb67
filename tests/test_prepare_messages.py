"""`pipeline prepare`'s messages: libav kept quiet, real option names, why nothing was kept."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pytest

from pipeline.comma2k19 import layout
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare
from tests.test_prepare_bad_input import _good

# Finding: libav's own messages reached stderr beside the (right) rejection.


def test_libav_messages_stay_out_of_the_log_even_when_its_logging_is_on(raw_tree, caplog):
    import av.logging

    from pipeline.comma2k19.segment import SegmentDataError
    from pipeline.prepare.video import decode_selected

    damaged = bytearray((_good(raw_tree) / layout.VIDEO).read_bytes())
    for i in np.random.default_rng(0).integers(200, len(damaged), 40):
        damaged[i] ^= 0xFF
    options = {"size": 32, "mode": "squash", "quality": 90}
    av.logging.set_level(av.logging.VERBOSE)  # as a library or a user may have set it
    try:
        with caplog.at_level("DEBUG"):
            decode_selected(io.BytesIO(bytes(damaged)), {0}, **options)
            with pytest.raises(SegmentDataError, match="corrupt_video"):
                decode_selected(io.BytesIO(np.random.default_rng(1).bytes(1 << 16)), {0}, **options)
        assert av.logging.get_level() == av.logging.VERBOSE  # restored afterwards
    finally:
        av.logging.set_level(None)
    assert not [r for r in caplog.records if r.name.startswith("libav")], caplog.text


# Finding: a rejection detail named --max-frame-mismatch, which was not an option.


def test_every_option_a_prepare_message_names_is_a_real_option():
    import typer.main

    from pipeline.cli import app

    command = typer.main.get_command(app)
    real = {
        o for c in ("prepare", "prepare-merge") for p in command.commands[c].params for o in p.opts
    }
    sources = [Path(fmt.__file__).parent, Path(layout.__file__).parent]
    named = set()
    for path in (p for folder in sources for p in folder.glob("*.py")):
        named |= set(re.findall(r"(--[a-z][a-z-]*[a-z])(?![a-z*-])", path.read_text()))
    assert named and named <= real, sorted(named - real)
    assert "--max-frame-mismatch" in named


# Finding: a short synthetic prepare rejected every segment as too_few_steps without saying
# which option to change.


def test_when_every_segment_is_rejected_the_error_counts_reasons_and_names_the_option(
    raw_tree, tmp_path
):
    from pipeline.core.errors import InputDataError
    from pipeline.prepare.rejections import all_rejected_message

    config = PrepareConfig()  # --min-steps 240: the 4 s segments give 16 steps
    with pytest.raises(InputDataError) as caught:
        prepare(Workspace(tmp_path / "ws"), source=SourceSpec("dir", raw_tree), config=config)
    message = str(caught.value)
    assert message.startswith("every segment was rejected (4 too_few_steps)")
    assert "16 steps at --fps 4, under --min-steps 240; lower --min-steps" in message
    assert "--seconds" not in message and "\n" not in message

    rejects = [
        {"segment_id": "a/0", "reason": "too_few_steps", "steps": 32, "detail": ""},
        {"segment_id": "b/0", "reason": "zero_speed", "detail": ""},
        {"segment_id": "c/0", "reason": "zero_speed", "detail": ""},
    ]
    synthetic = all_rejected_message(rejects, config, {"source": "synthetic"})
    assert "(1 too_few_steps, 2 zero_speed)" in synthetic
    assert "lower --min-steps (it defaults to --segment-steps) or --seconds" in synthetic
    assert "zero_speed: raise --max-zero-speed-share" in synthetic
    broken = [{"segment_id": "d/0", "reason": "corrupt_video", "detail": "no frame"}]
    assert all_rejected_message(broken, config, {}).endswith("first: d/0: no frame")
