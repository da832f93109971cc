"""Debian's chromium for the panel's browser tests and bench/panel.py: headless, software WebGL
(SwiftShader), launched by Playwright."""

from __future__ import annotations

import os

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--no-first-run"]


def launch_chromium(playwright, profile: str, **kwargs):
    """A persistent chromium context with its profile in ``profile`` (``FileNotFoundError``
    naming the fix when Debian's chromium is missing)."""
    if not os.path.exists(CHROMIUM):
        raise FileNotFoundError(f"{CHROMIUM} missing: scripts/setup.sh installs Debian's chromium for the panel tests")
    return playwright.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_ARGS,
                                                         headless=True, **kwargs)
