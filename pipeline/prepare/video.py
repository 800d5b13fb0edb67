"""Decode a bare HEVC stream with PyAV, keep chosen frames, resize them and encode JPEG."""

from __future__ import annotations

import contextlib
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from typing import BinaryIO

import av
import av.logging
import cv2
import numpy as np

from pipeline.comma2k19.segment import SegmentDataError

RESIZE_MODES = ("squash", "center-crop")


@dataclass(frozen=True)
class DecodedFrames:
    """JPEG bytes keyed by source frame index, and how many frames the stream held."""

    jpegs: dict[int, bytes]
    decoded: int


def resize_frame(bgr: np.ndarray, size: int, mode: str) -> np.ndarray:
    """Squash the whole frame to size x size (DCG), or crop its centre square first."""
    if mode == "center-crop":
        h, w = bgr.shape[:2]
        side = min(h, w)
        top, left = (h - side) // 2, (w - side) // 2
        bgr = bgr[top : top + side, left : left + side]
    return cv2.resize(bgr, (size, size), interpolation=cv2.INTER_AREA)


def encode_jpeg(bgr: np.ndarray, quality: int) -> bytes:
    """A frame as JPEG bytes at the given quality."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise SegmentDataError("jpeg_encode_failed", "OpenCV could not encode a frame")
    return buf.tobytes()


def decode_selected(
    video: BinaryIO,
    wanted: set[int],
    *,
    size: int,
    mode: str,
    quality: int,
    threads: int = 1,
) -> DecodedFrames:
    """Decode the whole stream once, converting only the wanted frames.

    The last decoded frame is always converted too, so a caller whose stream turns out shorter
    than its frame times can fall back to it. A stream that fails to decode is a
    SegmentDataError: a truncated or corrupt video (or a zip member failing its CRC check)
    never silently yields fewer frames.
    """
    jpegs: dict[int, bytes] = {}
    decoded = 0
    last = None

    def keep(frame: av.VideoFrame, index: int) -> None:
        bgr = frame.to_ndarray(format="bgr24")
        jpegs[index] = encode_jpeg(resize_frame(bgr, size, mode), quality)

    with quiet_libav() as logs:
        try:
            with av.open(video, format="hevc") as container:
                stream = container.streams.video[0]
                stream.thread_type = "AUTO"
                stream.codec_context.thread_count = threads
                for frame in container.decode(stream):
                    if decoded in wanted:
                        keep(frame, decoded)
                    last = frame
                    decoded += 1
        except (av.FFmpegError, ValueError, IndexError) as exc:
            raise SegmentDataError(
                "corrupt_video",
                f"HEVC decode failed after {decoded} frames ({exc}){libav_note(logs)}",
            ) from None
        except (OSError, zipfile.BadZipFile) as exc:  # the stream's bytes could not be read
            raise SegmentDataError(
                "corrupt_video",
                f"reading the HEVC stream failed after {decoded} frames ({exc})",
                read_error=True,
            ) from None
    if decoded == 0:
        raise SegmentDataError(
            "corrupt_video", f"the HEVC stream holds no decodable frame{libav_note(logs)}"
        )
    if decoded - 1 not in jpegs:
        keep(last, decoded - 1)
    return DecodedFrames(jpegs, decoded)


@contextlib.contextmanager
def quiet_libav() -> Iterator[list]:
    """Keep FFmpeg's own log off stderr, whatever level was set; its errors are collected.

    A damaged stream is a rejection whose detail quotes libav's last error (`libav_note`).
    """
    previous = av.logging.get_level()
    av.logging.set_level(av.logging.ERROR)
    try:
        with av.logging.Capture(local=False) as logs:
            yield logs
    finally:
        av.logging.set_level(previous)


def libav_note(logs: list) -> str:
    """'; libav: <its last message>' for a rejection detail, or nothing."""
    return f"; libav: {logs[-1][2].strip()}" if logs else ""
