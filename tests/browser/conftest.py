"""Fixtures for the dashboard's browser tests: a real farm, Debian's Chromium, pages.

Chromium is Debian's ``chromium`` package (``.ci/run`` installs it), driven by Playwright
for Python; Playwright never downloads a browser here. Without either, the tests skip.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from .farm import TOKEN, FarmUp

CHROMIUM = os.environ.get("MLTFARM_CHROMIUM", "/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.browser


def _need_browser() -> None:
    # On a developer's machine a missing piece skips; in CI (.ci/run installs them) it fails.
    miss = pytest.fail if os.environ.get("CI") else pytest.skip
    if shutil.which("redis-server") is None:
        miss("redis-server is not installed")
    if not Path(CHROMIUM).exists():
        miss(f"{CHROMIUM} is missing (Debian: apt-get install chromium)")
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        miss("playwright is not installed (pip install -e '.[dev]')")


@pytest.fixture(scope="session")
def farm(tmp_path_factory):
    _need_browser()
    f = FarmUp(tmp_path_factory.mktemp("farm")).start()
    yield f
    f.stop()


@pytest.fixture(scope="session")
def browser():
    _need_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        yield b
        b.close()


class PageErrors(list):
    """JavaScript exceptions and CSP violations seen by a page."""


@pytest.fixture
def new_page(browser, farm):
    """new_page(signed_in=True): a fresh tab (its own sessionStorage) on the farm."""
    contexts = []
    errors = PageErrors()

    def make(signed_in: bool = True):
        ctx = browser.new_context(viewport={"width": 1440, "height": 960}, accept_downloads=True)
        contexts.append(ctx)
        if signed_in:
            ctx.add_init_script(f"sessionStorage.setItem('mltfarm.token', {TOKEN!r})")
        page = ctx.new_page()
        page.set_default_timeout(20_000)
        page.on("pageerror", lambda e: errors.append(f"pageerror: {e}"))
        page.on(
            "console",
            lambda m: (
                errors.append(f"console: {m.text}")
                if m.type == "error" and "Content Security Policy" in m.text
                else None
            ),
        )
        return page

    make.errors = errors  # type: ignore[attr-defined]
    yield make
    for c in contexts:
        c.close()
    assert not errors, errors


def screenshot(page, name: str, tmp_path: Path) -> Path:
    """Save a screenshot: under $MLTFARM_SCREENSHOT_DIR (docs/dashboard for the README)
    when set, else in the test's tmp folder."""
    out = Path(os.environ.get("MLTFARM_SCREENSHOT_DIR") or tmp_path)
    if not out.is_absolute():
        out = REPO / out
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.png"
    page.screenshot(path=str(path), full_page=True)
    return path
