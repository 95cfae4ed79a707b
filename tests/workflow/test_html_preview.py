"""`preview --html` opened in headless Chromium (Debian's chromium-headless-shell, driven by Playwright with no
browser download): the page loads offline, the avatar is drawn, it moves between two frames, and the legend shows
each frame's hand sources."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest

from bundle_fixtures import make_run_dir
from tamaththul3d.workflow.cli import main
from tamaththul3d.workflow.tools.html_preview import ENV_THREE_DIR, html_preview
from tamaththul3d.workflow.tools.preview import PreviewError

CHROMIUM = os.environ.get("TAMATHTHUL3D_CHROMIUM") or shutil.which("chromium-headless-shell") or \
    shutil.which("chromium")
#: What a sandboxed CI machine needs: no GPU (SwiftShader's software WebGL), no sandbox, nothing fetched.
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--use-angle=swiftshader",
                  "--enable-unsafe-swiftshader"]
BACKGROUND_RGB = (17, 17, 17)   # the page's scene background, 0x111111


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_run_dir(tmp_path_factory.mktemp("run"), videos=1, shard_size=1, frames=[12], failed=())


@pytest.fixture(scope="module")
def page_file(run, tmp_path_factory, body_model):
    import cv2

    video = tmp_path_factory.mktemp("video") / "clip.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (320, 240))
    for i in range(12):
        writer.write(np.full((240, 320, 3), 20 * i, np.uint8))
    writer.release()
    return html_preview(run.base, "vid000", tmp_path_factory.mktemp("page") / "vid000.html", video_path=str(video),
                        body_model=body_model)


def _drawn_share(png: bytes) -> float:
    import cv2

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
    return float((np.abs(image - BACKGROUND_RGB).sum(-1) > 30).mean())


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium-headless-shell or chromium on PATH: apt-get install "
                                             "chromium-headless-shell (scripts/setup-animation.sh does)")
def test_page_plays_offline_in_headless_chromium(page_file, run):
    playwright = pytest.importorskip("playwright.sync_api", reason="playwright is not installed: "
                                                                   "scripts/setup-animation.sh installs it")
    import pyarrow.parquet as pq
    rows = pq.read_table(Path(run.base) / "stages" / "smoothed" / "shard-00000.parquet")
    requests: list[str] = []
    with playwright.sync_playwright() as p, tempfile.TemporaryDirectory() as profile:
        browser = p.chromium.launch_persistent_context(profile, executable_path=CHROMIUM, args=CHROMIUM_FLAGS,
                                                       headless=True, viewport={"width": 1100, "height": 600})
        try:
            page = browser.new_page()
            page.on("request", lambda r: requests.append(r.url))
            page.goto(page_file.as_uri())
            page.wait_for_function("window.preview && (window.preview.ready || window.preview.error)",
                                   timeout=90_000)
            assert page.evaluate("window.preview.error") is None
            assert page.evaluate("window.preview.frames") == rows.num_rows
            shots, legends = {}, {}
            for frame in (0, rows.num_rows - 1):
                assert page.evaluate(f"window.preview.seekFrame({frame})") == frame
                shots[frame] = page.locator("#view").screenshot()
                legends[frame] = (page.inner_text("#left-source"), page.inner_text("#right-source"))
            assert page.locator("video#video").get_attribute("src").startswith("data:video/mp4;base64,")
        finally:
            browser.close()
    first, last = shots.values()
    assert _drawn_share(first) > 0.03 and _drawn_share(last) > 0.03       # the avatar is drawn
    import cv2
    a, b = (cv2.imdecode(np.frombuffer(s, np.uint8), cv2.IMREAD_GRAYSCALE).astype(int) for s in (first, last))
    assert (np.abs(a - b) > 30).mean() > 0.002                            # and it moved
    for frame, (left, right) in legends.items():
        assert (left, right) == (rows.column("left_hand_source")[frame].as_py(),
                                 rows.column("right_hand_source")[frame].as_py())
    assert all(url.startswith(("file:", "data:", "blob:")) for url in requests), requests  # nothing fetched


def test_page_refusals(run, tmp_path, body_model, monkeypatch):
    with pytest.raises(PreviewError, match=r"\.html"):
        html_preview(run.base, "vid000", tmp_path / "out.mp4", body_model=body_model)
    monkeypatch.setenv(ENV_THREE_DIR, str(tmp_path / "no-three"))
    with pytest.raises(PreviewError, match="npm install"):
        html_preview(run.base, "vid000", tmp_path / "out.html", body_model=body_model)
    assert not (tmp_path / "out.html").exists()


def test_cli_preview_html(run, tmp_path, standin_model_dir, capsys):
    out = tmp_path / "p.html"
    code = main(["preview", str(run.base), "--video", "vid000", "--out", str(out), "--html",
                 "--set", f"body_model.path={standin_model_dir}"])
    assert code == 0 and out.is_file() and "wrote" in capsys.readouterr().out
    text = out.read_text()
    assert '<script type="importmap">' in text and "https://" not in text.split("<script type=\"module\">")[1]
