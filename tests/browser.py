"""Load a page in headless Debian chromium from a file:// URL: its console lines, DOM and a
screenshot. Bounded in time; the profile lives in a temporary folder and nothing is fetched.
"""

from __future__ import annotations

import re
import subprocess
from dataclasses import dataclass
from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-logging=stderr",
    "--v=0",
)
CONSOLE = re.compile(r":INFO:CONSOLE[^\]]*\] (.*)")
TIMEOUT_S = 60


@dataclass(frozen=True)
class PageLoad:
    """What chromium reported: console messages (the page logs none), the DOM, a screenshot."""

    console: list[str]
    dom: str
    screenshot: Path


def _chromium(args: list[str], profile: Path) -> subprocess.CompletedProcess:
    if not CHROMIUM.is_file():
        raise AssertionError(f"{CHROMIUM} is missing: install Debian chromium (make system)")
    return subprocess.run(
        [str(CHROMIUM), *FLAGS, f"--user-data-dir={profile}", *args],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        check=False,
    )


def load_page(page: Path, work: Path, size: tuple[int, int] = (1400, 2000)) -> PageLoad:
    """Dump the DOM (after scripts ran) and take a screenshot of the page at size (w, h)."""
    url = page.resolve().as_uri()
    dumped = _chromium(["--dump-dom", url], work / "profile-dom")
    shot = work / "screenshot.png"
    taken = _chromium(
        [f"--screenshot={shot}", f"--window-size={size[0]},{size[1]}", "--hide-scrollbars", url],
        work / "profile-shot",
    )
    if dumped.returncode or taken.returncode:
        raise AssertionError(f"chromium failed: {dumped.stderr[-2000:]}{taken.stderr[-2000:]}")
    console = [m.group(1) for m in CONSOLE.finditer(dumped.stderr + taken.stderr)]
    return PageLoad(console, dumped.stdout, shot)
