"""A real headless Chromium for the tests that look at a page (the operator panel, the Rerun web
viewer): Debian's `chromium` driven through its `chromedriver` by Selenium (the dev extra).
``tools/install-chromium.sh`` (the Makefile's install step) installs both where it can; where it
could not, ``chromium()`` skips the test with the reason.

Software rendering (SwiftShader) draws WebGL without a GPU, so the Rerun viewer renders here as
it does on a lab PC. Each browser has a profile directory of its own and dies with the test."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from piezod.runtime.rt import die_with_parent
from piezod.testing import record_for_reaper, start_time

WINDOW = (1600, 1000)  # px: the panel and the viewer's views laid out as on a desktop screen


def missing() -> str | None:
    """Why no browser test can run here, or None."""
    for exe in ("chromium", "chromedriver"):
        if shutil.which(exe) is None:
            return f"no {exe} on PATH (tools/install-chromium.sh installs Debian's chromium chromium-driver as root)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "no selenium (the dev extra)"
    return None


@contextmanager
def chromium(width: int = WINDOW[0], height: int = WINDOW[1], webgl: bool = True) -> Iterator:
    """A headless Chromium (selenium.webdriver.Chrome), quit at the end whatever happens. webgl
    False: no GPU emulation at all (``--disable-gpu``: the page is rastered on the CPU, as a
    browser without a usable GPU does) for pages that draw no WebGL, such as the panel's."""
    why = missing()
    if why:
        pytest.skip(why)
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    profile = tempfile.mkdtemp(prefix="pzd-chromium-")
    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "chromium"
    gpu = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist") if webgl else \
        ("--disable-gpu",)
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", *gpu, f"--window-size={width},{height}",
                f"--user-data-dir={profile}", "--no-first-run", "--disable-extensions",
                "--disable-background-networking", "--disable-component-update"):
        opts.add_argument(arg)
    # chromedriver dies with this process and leads a process group (Chromium and its helpers
    # inherit it), recorded for the session's reaper (tests/reaper.py): a killed pytest leaves no browser
    service = Service(shutil.which("chromedriver") or "chromedriver",
                      popen_kw={"preexec_fn": die_with_parent(), "process_group": 0})
    driver = webdriver.Chrome(service=service, options=opts)
    proc = service.process
    if proc is not None and (started := start_time(proc.pid)) is not None:
        record_for_reaper("group", proc.pid, started)
    try:
        yield driver
    finally:
        try:
            driver.quit()
        finally:
            shutil.rmtree(profile, ignore_errors=True)
