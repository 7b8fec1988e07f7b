"""A real headless Chromium for the web view's tests: Debian's /usr/bin/chromium driven by Playwright (never a
downloaded browser build).  .ci/run installs the chromium package."""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile

CHROMIUM = os.environ.get("QUADSWARM_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage"]


@contextlib.contextmanager
def chromium():
    """A fresh browser context (its own --user-data-dir, removed after)."""
    from playwright.sync_api import sync_playwright

    if not os.path.exists(CHROMIUM):
        raise RuntimeError(f"{CHROMIUM} not found: install Debian's chromium package (.ci/run does)")
    profile = tempfile.mkdtemp(prefix="quadswarm-chromium-")
    try:
        with sync_playwright() as p:
            ctx = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, headless=True, args=ARGS,
                                                       viewport={"width": 1400, "height": 900})
            try:
                yield ctx
            finally:
                ctx.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)


class Page:
    """A page that records console errors and uncaught exceptions."""

    def __init__(self, ctx, url: str) -> None:
        self.errors: list[str] = []
        self.page = ctx.new_page()
        self.page.on("console", lambda m: self.errors.append(f"console.{m.type}: {m.text}")
                     if m.type in ("error", "warning") else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        self.page.goto(url)

    def js(self, expr: str, arg=None):
        return self.page.evaluate(expr, arg)

    def wait(self, expr: str, arg=None, timeout_s: float = 10.0) -> None:
        self.page.wait_for_function(expr, arg=arg, timeout=timeout_s * 1000)

    def wait_fleet_time(self, t_s: float, timeout_s: float = 10.0) -> None:
        self.wait("t => window.quadswarm.last && window.quadswarm.last.fleet_t_s >= t - 1e-9", t_s, timeout_s)

    def rows(self) -> list[dict]:
        return self.js("""() => [...document.querySelectorAll('#vehicles tbody tr')].map(tr => ({
            sysid: Number(tr.dataset.sysid), lost: tr.dataset.lost === '1',
            cells: [...tr.cells].map(c => c.textContent)}))""")

    def screenshot(self, path) -> None:
        self.page.screenshot(path=str(path), full_page=True)

    def close(self) -> None:
        self.page.close()
