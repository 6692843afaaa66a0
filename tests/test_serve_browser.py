"""``vega-hf serve`` end to end in a real browser: Debian's headless Chromium driven by Playwright.

The app (embedded model) is served on 127.0.0.1 at a free port from this process; Chromium starts with a new
empty profile and the flags this machine needs (no background networking: the network is closed). Nothing
downloads a browser: Playwright only drives /usr/bin/chromium (``.ci/run`` installs Debian's package).
"""

import importlib.util
import os
import re
import shutil
import socket
from pathlib import Path

import pytest

# Found, not imported: every pytest-xdist worker collects this file, and importing gradio costs each one seconds.
MISSING = [name for name in ("gradio", "playwright") if importlib.util.find_spec(name) is None]

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
# The README's picture; a test run rewrites it only when asked (VEGA_HF_UPDATE_SCREENSHOT=1), so the suite never
# modifies the checkout; otherwise the screenshot goes to the test's temporary folder.
DOCS_SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "serve.png"
TIMEOUT_MS = 60_000

# CI (.ci/run installs chromium) must run these tests, never skip them.
pytestmark = [pytest.mark.skipif(not Path(CHROMIUM).is_file() and not os.environ.get("CI"),
                                 reason="Debian chromium is not installed"),
              pytest.mark.skipif(bool(MISSING), reason=f"not installed: {MISSING}")]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    from vega_hf.serve.app import build_app, launch

    demo = build_app()
    port = _free_port()
    # Concurrent users wait in one queue (one call at a time on the one model), up to 32 of them.
    assert demo._queue.default_concurrency_limit == 1 and demo._queue.max_size == 32
    assert {fn.concurrency_limit for fn in demo.fns.values()} == {"default"}
    launch(demo, "127.0.0.1", port, prevent_thread_lock=True)
    yield f"http://127.0.0.1:{port}/"
    demo.close()


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=CHROMIUM, headless=True, args=FLAGS,
            viewport={"width": 1280, "height": 1000})
        yield context
        context.close()


@pytest.fixture(scope="module")
def page(browser, server):
    """One page for the file's tests: loading gradio's page costs Chromium ~1.2-2.6 s of CPU each time."""
    page = browser.new_page()
    page.goto(server, wait_until="domcontentloaded")
    page.locator("#instruction textarea").wait_for(timeout=TIMEOUT_MS)
    yield page
    page.close()


# The status line once a call is done: its message alone (while the call runs, gradio puts its timer, "0.3s",
# before the previous message) and not the previous call's.
_DONE = """([selector, before]) => {
    const text = document.querySelector(selector).innerText.trim();
    return text !== before && /^(Planned|Error)/.test(text);
}"""


def _plan(page, text: str) -> str:
    """The status line of one click on Plan. The page is reused, so the status may still show the previous
    call's message: each call of these tests expects another message than the one before it (an unchanged
    message would time out, never pass)."""
    status = page.locator("#status")
    before = status.inner_text().strip()
    page.locator("#instruction textarea").fill(text)
    page.locator("#plan-button").click()
    page.wait_for_function(_DONE, arg=["#status", before], timeout=TIMEOUT_MS)
    return status.inner_text().strip()


def _image_size(page, elem_id: str) -> list[int]:
    img = page.locator(f"#{elem_id} img").first
    img.wait_for(timeout=TIMEOUT_MS)
    return img.evaluate("e => e.complete ? [e.naturalWidth, e.naturalHeight] : [0, 0]")


def test_plan_a_sim_scene_in_the_browser_and_save_the_screenshot(page, tmp_path):
    status = _plan(page, "Brake to a stop in your lane.")  # typed: the sim's phrasing of this scene's stop
    assert status.startswith("Planned InstructScene-Sim seed 10000000 (t_junction"), status
    assert _image_size(page, "front") == [512, 288]  # the t0 frame at 2x with the plans drawn
    assert _image_size(page, "bev") == [288, 288]
    assert _image_size(page, "future")[1] == 192  # the imagined future frame, enlarged
    reading = page.locator("#reading").inner_text()
    match = re.search(r"plan \(#(\d+) of (\d+)\): speed: (\w+), turn: (\w+).*PDMS of the chosen plan ([\d.]+)",
                      reading)
    assert match, reading
    chosen, n, pdms = int(match[1]), int(match[2]), float(match[5])
    assert n == 9 and 0 <= chosen < n and 0.0 <= pdms <= 1.0
    rows = page.locator("#pdm [role=row]")  # gradio's grid: a header row, then one row per plan
    assert rows.count() == 1 + n
    cells = rows.nth(1 + chosen).locator("[role=gridcell]").all_inner_texts()
    assert cells[0].strip() == f"✔ {chosen}"  # the chosen plan is marked
    values = [float(c) for c in cells[1:] if c.strip()]  # NC ... EPDMS (EC is empty: no previous frame)
    assert len(values) >= 11 and all(0.0 <= v <= 1.0 for v in values)
    assert abs(float(cells[11]) - pdms) < 1e-3  # the PDMS column agrees with the reading
    assert "Traceback" not in page.content()
    target = DOCS_SCREENSHOT if os.environ.get("VEGA_HF_UPDATE_SCREENSHOT") == "1" else tmp_path / "serve.png"
    shot = tmp_path / "full.png"
    page.screenshot(path=str(shot), full_page=True)
    _shrink_png(shot, target)
    assert target.stat().st_size > 10_000


def _shrink_png(src: Path, dst: Path, width: int = 1000) -> None:
    """The screenshot at ``width`` pixels, 256 colours (the README's picture stays ~150 KB), written atomically."""
    from PIL import Image

    from vega_hf.utils.io import atomic_open

    with Image.open(src) as im:
        im = im.convert("RGB")
        im = im.resize((width, im.size[1] * width // im.size[0]), Image.LANCZOS).quantize(256)
    with atomic_open(dst, "wb") as f:
        im.save(f, format="PNG", optimize=True)
    src.unlink()


def _upload(page, paths) -> None:
    """The upload source, the file box emptied (its Clear button: a second upload adds to the files, and a reload
    would cost Chromium ~1.2 s of CPU), then ``paths`` in one upload; waits until the box lists exactly them."""
    from playwright.sync_api import expect

    page.locator("#source label", has_text="upload frames").click()
    listed = page.locator("#frames button[aria-label='Remove this file']")  # one per file in the box
    clear = page.locator("#frames button[aria-label='Clear']")
    if clear.count():
        clear.click()
    expect(listed).to_have_count(0, timeout=TIMEOUT_MS)
    page.locator("#frames input[type=file]").set_input_files([str(p) for p in paths])
    page.locator("#frames", has_text=Path(paths[-1]).stem).wait_for(timeout=TIMEOUT_MS)  # name and suffix: 2 spans
    expect(listed).to_have_count(len(paths), timeout=TIMEOUT_MS)


def _png_header(width: int, height: int) -> bytes:
    """A 1-bit grey PNG that declares ``width`` x ``height`` pixels but holds 100 bytes of pixel data: 69 bytes to
    write (a real 10k x 10k one costs ~0.4 s to encode), and decoding it fails ("image file is truncated"), so
    the size message proves the upload was refused before it was decoded."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 1, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 100))
            + chunk(b"IEND", b""))


def test_bad_input_gets_a_message_in_the_page(page, tmp_path):
    from PIL import Image

    assert _plan(page, "   ") == "Error: Type an instruction (or pick a suggested one) before planning."
    frames = []
    for i in range(4):
        frames.append(tmp_path / f"frame{i}.png")
        Image.new("RGB", (256, 144), (90 + 20 * i, 90, 90)).save(frames[-1])
    _upload(page, frames[:3])
    assert "exactly 4 front-camera frames" in _plan(page, "Keep your lane.")
    text = tmp_path / "notes.txt"
    text.write_text("not an image\n")
    _upload(page, frames[:3] + [text])
    assert "'notes.txt' is not a PNG, JPEG or WebP image" in _plan(page, "Keep your lane.")
    huge = tmp_path / "huge.png"
    huge.write_bytes(_png_header(10_000, 10_000))  # 100 M pixels to decode, were it decoded
    _upload(page, frames[:3] + [huge])
    assert "'huge.png' is 10000 x 10000 pixels" in _plan(page, "Keep your lane.")
    assert "Traceback" not in page.content()
    _upload(page, frames)  # four good frames: planned without a map (front view and an empty grid, no scores)
    assert _plan(page, "Keep your lane.").startswith("Planned 4 uploaded frames")
    assert _image_size(page, "front") == [512, 288] and page.locator("#pdm [role=row]").count() <= 2
