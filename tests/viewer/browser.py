"""Headless chromium for the viewer tests: Debian's ``/usr/bin/chromium`` driven by playwright (no
browser download), and a decoder for the frames viser sends the page."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest

CHROMIUM = Path(os.environ.get("TOOLKIT_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def why_no_browser() -> str | None:
    """Why the browser tests cannot run here, or ``None``."""
    if not CHROMIUM.is_file():
        return f"no chromium at {CHROMIUM} (apt-get install chromium; .ci/run does)"
    if importlib.util.find_spec("playwright") is None:
        return "playwright is not installed (pip install '.[dev]')"
    return None


def launch_browser():
    """``(playwright, browser)``; skips the test with the reason when there is no browser."""
    reason = why_no_browser()
    if reason:
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    return pw, pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)


def viser_messages(payload) -> list:
    """The messages of one viser websocket frame (zstd-compressed msgpack after two 8-byte lengths)."""
    import msgspec
    import zstandard

    if not isinstance(payload, (bytes, bytearray)) or len(payload) < 16:
        return []
    size = int.from_bytes(payload[:8], "little")
    compressed = int.from_bytes(payload[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(bytes(payload[16:16 + compressed]), max_output_size=size)
    return list(msgspec.msgpack.decode(inner).get("messages", []))
