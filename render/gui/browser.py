"""Headless Chromium for driving the editor page: how its browser tests and its benchmark start it.

Debian's ``chromium`` (``apt-get install chromium``), or the one ``JAXHAND_CHROMIUM`` names;
Playwright's own browser download is never used. WebGL runs in software (SwiftShader).
"""

from __future__ import annotations

import os
import shutil

__all__ = ["CHROMIUM_FLAGS", "chromium_path", "launch_chromium"]

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def chromium_path() -> str:
    """The Chromium executable: ``$JAXHAND_CHROMIUM``, else ``chromium`` on the PATH, else
    ``/usr/bin/chromium`` (which may not exist: check with ``os.path.exists``)."""
    return os.environ.get("JAXHAND_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"


def launch_chromium(playwright):
    """A headless browser of ``playwright`` (a ``sync_playwright()`` instance) on that Chromium."""
    return playwright.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_FLAGS, headless=True)
