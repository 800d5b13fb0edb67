"""Why prepare kept no segment: the count per reason and, for a filter, the option to change."""

from __future__ import annotations

from pipeline.prepare.segment import PrepareConfig

# The option that loosens each filter of prepare/segment.py (too_few_steps is worded with counts).
FILTER_FIXES = {
    "can_coverage": "raise --max-uncovered-share (or --can-max-gap-s)",
    "zero_speed": "raise --max-zero-speed-share",
    "no_lead": "raise --max-no-lead-share (or --lead-lateral-m, --lead-max-age-s)",
    "frame_gap": "raise --max-frame-offset-s",
    "video_shorter_than_frame_times": "raise --max-frame-mismatch (or lower --min-steps)",
}


def all_rejected_message(rejects: list[dict], config: PrepareConfig, description: dict) -> str:
    """Why no segment is left: the count per reason and, for a filter, the option to change."""
    counts: dict[str, int] = {}
    for r in rejects:
        counts[r["reason"]] = counts.get(r["reason"], 0) + 1
    listed = ", ".join(f"{n} {reason}" for reason, n in sorted(counts.items()))
    fixes = [
        f"{reason}: {FILTER_FIXES[reason]}" for reason in sorted(counts) if reason in FILTER_FIXES
    ]
    if "too_few_steps" in counts:
        longest = max(r.get("steps", 0) for r in rejects if r["reason"] == "too_few_steps")
        longer = " or --seconds" if description.get("source") == "synthetic" else ""
        fixes.insert(
            0,
            f"too_few_steps: the longest segment gave {longest} steps at --fps {config.fps:g}, "
            f"under --min-steps {config.min_steps}; lower --min-steps (it defaults to "
            f"--segment-steps){longer}",
        )
    text = f"every segment was rejected ({listed or 'none found'})"
    if fixes:
        return "; ".join([text, *fixes])
    return f"{text}; first: {rejects[0]['segment_id']}: {rejects[0]['detail']}" if rejects else text
