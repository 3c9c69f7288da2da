"""The headless Chromium the report tests look at pages with, at desktop and phone width."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image


def chromium() -> str:
    """Path of the chromium binary; without one a CI run fails and a local run skips."""
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (apt-get install chromium)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return found


# Headless Chromium's window is at least 500 px wide, so the phone is an iframe of 390 CSS px
# (an iPhone 12-15) in a wrapper page that reads the frame's layout (same origin under
# --allow-file-access-from-files) onto its own <body>.
PHONE = """<!DOCTYPE html><html><body style="margin:0">
<iframe id="page" src="PAGE" style="width:390px;height:2400px;border:0"></iframe>
<script>
document.getElementById("page").addEventListener("load", function () {
  var doc = this.contentDocument;
  doc.scrollingElement.scrollTop = SCROLL;
  setTimeout(function () {
    var right = 0, tables = doc.querySelectorAll("table");
    for (var i = 0; i < tables.length; i++) { right = Math.max(right, Math.ceil(tables[i].getBoundingClientRect().right)); }
    var out = document.body;
    out.setAttribute("data-images-expected", doc.body.getAttribute("data-images-expected"));
    out.setAttribute("data-images-loaded", doc.body.getAttribute("data-images-loaded"));
    out.setAttribute("data-viewport-width", String(doc.documentElement.clientWidth));
    out.setAttribute("data-scroll-width", String(doc.documentElement.scrollWidth));
    out.setAttribute("data-tables-right", String(right));
    out.setAttribute("data-scroll-top", String(Math.round(doc.scrollingElement.scrollTop)));
    var marks = doc.querySelectorAll(".nm"), shown = 0;
    for (var j = 0; j < marks.length; j++) { var box = marks[j].getBoundingClientRect(); if (box.width > 0 && box.height > 0) { shown++; } }
    out.setAttribute("data-not-measured", String(marks.length));
    out.setAttribute("data-not-measured-shown", String(shown));
  }, 200);
});
</script></body></html>
"""


def browse(page: Path, tmp_path: Path, width: int | None, scroll: int = 0) -> tuple[dict[str, int], np.ndarray]:
    """(numbers on the page's <body> after load, screenshot pixels) of ``page`` on a desktop
    window 1200 px wide (``width`` None) or a phone ``width`` CSS px wide, scrolled down ``scroll`` px."""
    browser = chromium()
    if width is not None:
        wrapper = page.with_name(f"phone-{width}{f'-at-{scroll}' if scroll else ''}.html")
        wrapper.write_text(PHONE.replace("PAGE", page.name).replace("390px", f"{width}px").replace("SCROLL", str(scroll)), encoding="utf-8")
        page = wrapper
    flags = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--no-first-run", "--hide-scrollbars", "--allow-file-access-from-files",
        f"--user-data-dir={tmp_path / f'profile-{width}'}", "--virtual-time-budget=5000",
        f"--window-size={1200 if width is None else 500},2400",
    ]
    dom = subprocess.run([browser, *flags, "--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", dom.stdout).group(1)
    numbers = {k: int(v) for k, v in re.findall(r'data-([a-z-]+)="(\d+)"', body)}
    shot = tmp_path / f"{page.stem}.png"
    run = subprocess.run([browser, *flags, f"--screenshot={shot}", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.is_file(), run.stderr[-2000:]
    return numbers, np.asarray(Image.open(shot).convert("RGB"))


def filled_rows(pixels: np.ndarray, rgb: tuple[int, int, int]) -> np.ndarray:
    """Rows where ``rgb`` covers a third of the width."""
    fill = np.all(np.abs(pixels.astype(int) - rgb) <= 3, axis=-1)
    return np.nonzero(fill.mean(axis=1) > 0.33)[0]
