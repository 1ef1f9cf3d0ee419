"""The --viewer page: self-contained, and in a real browser (headless Chromium) it loads without
console errors, draws the RGB, depth and point cloud, reads out `_depth.npy` under the pointer,
and rotates and zooms with the mouse."""

import base64
import json
import os
import re

import cv2
import numpy as np
import pytest
from _browser import Chromium, find_chromium
from conftest import DATA, fixture_path

from unidepth_jax import cli
from unidepth_jax.viewer import grid_stride, viewer_html


def test_grid_stride():
    for h, w, m in [(480, 640, 200_000), (48, 64, 100), (3000, 4000, 1_000_000), (5, 7, 1)]:
        s = grid_stride(h, w, m)
        assert -(-h // s) * -(-w // s) <= m
        assert s == 1 or -(-h // (s - 1)) * -(-w // (s - 1)) > m  # the smallest such stride


def test_page_is_self_contained_and_embeds_the_exact_depth():
    rng = np.random.default_rng(0)
    h, w = 30, 40
    depth = rng.uniform(0.5, 9.0, (h, w)).astype(np.float32)
    depth[3, 4] = 0.0
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    pts = rng.normal(size=(h, w, 3)).astype(np.float32)
    K = np.array([[40.0, 0, 20], [0, 40, 15], [0, 0, 1]])
    page, stats = viewer_html(rgb, depth, pts, K, max_points=300, title="<t>")
    assert stats["points"] <= 300 and stats["point_stride"] == 2
    assert stats["points"] == (depth[::2, ::2] > 0).sum()
    # Nothing is fetched: every src/href is a data: URI, no script or style comes from a URL.
    for attr in re.findall(r'(?:src|href)="([^"]*)"', page):
        assert attr.startswith("data:"), attr[:40]
    assert not re.search(r"https?://|<script[^>]+src=|@import|url\(", page)
    assert "&lt;t&gt;" in page and "<t>" not in page
    blob = re.search(r'<script type="text/plain" id="depth-f32">([^<]*)<', page).group(1)
    np.testing.assert_array_equal(np.frombuffer(base64.b64decode(blob), "<f4").reshape(h, w), depth)
    # Large images are embedded on a grid; the readout then names original pixels.
    _, big = viewer_html(rgb, depth, pts, K, max_pixels=400)
    assert big["grid_stride"] == 2 and big["grid"] == [15, 20]


def _require_browser():
    if find_chromium() is None:
        msg = "headless Chromium is not installed (apt-get install chromium; .ci/run does)"
        if os.environ.get("UNIDEPTH_JAX_REQUIRE_BROWSER"):
            pytest.fail(msg)
        pytest.skip(msg)


@pytest.fixture(scope="module")
def browser():
    _require_browser()
    with Chromium(width=1280, height=1000) as b:
        yield b


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """`predict --viewer` on the demo image (tiny_a): the page and the files beside it."""
    out = tmp_path_factory.mktemp("viewer")
    argv = ["predict", str(DATA / "demo" / "rgb.png"), "--ckpt", str(fixture_path("tiny_a"))]
    argv += ["--out", str(out), "--viewer", "--viewer-points", "20000", "--no-progress"]
    argv += ["--intrinsics", str(DATA / "demo" / "intrinsics.npy")]
    assert cli.main(argv) == 0
    return out


def _rect(b, element_id):
    js = f"(() => {{ const r = document.getElementById('{element_id}').getBoundingClientRect();"
    return b.eval(js + " return [r.left, r.top, r.width, r.height]; })()")


def _crop(png, rect, border=2):
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    x, y, w, h = (int(round(v)) for v in rect)
    return img[y + border : y + h - border, x + border : x + w - border].astype(np.float64)


def test_viewer_in_headless_chromium(browser, page, tmp_path):
    b = browser
    html, depth = page / "rgb.html", np.load(page / "rgb_depth.npy")
    meta = json.loads((page / "rgb.json").read_text())
    b.clear_events()
    b.open(html.as_uri())
    state = b.wait_for("window.unidepthViewer.ready && window.unidepthViewer")
    assert state["webgl"], "WebGL unavailable: the point cloud was not drawn"
    h, w = depth.shape
    ps = grid_stride(h, w, 20000)
    assert 0 < state["points"] <= 20000
    assert state["points"] == (depth[::ps, ::ps] > 0).sum()

    # The readout under the pointer is _depth.npy at that pixel (over either image). The
    # protocol moves the pointer to whole CSS pixels, so pick those and work out the image
    # pixel under each.
    gs = grid_stride(h, w, 1_000_000)
    gh, gw = -(-h // gs), -(-w // gs)
    spots = [("depth", 0.0, 0.0), ("depth", 0.37, 0.52), ("rgb", 0.999, 0.999), ("rgb", 0.6, 0.1)]
    for element, fx, fy in spots:
        x, y, rw, rh = _rect(b, element)
        px = float(min(max(np.ceil(x), np.floor(x + fx * rw)), np.ceil(x + rw) - 1))
        py = float(min(max(np.ceil(y), np.floor(y + fy * rh)), np.ceil(y + rh) - 1))
        j, i = int((px - x) / rw * gw), int((py - y) / rh * gh)
        b.mouse("mouseMoved", px, py)
        got = json.loads(b.eval("JSON.stringify(document.getElementById('readout').dataset)"))
        text = b.eval("document.getElementById('readout').textContent")
        want = float(depth[i * gs, j * gs])
        assert (int(got["u"]), int(got["v"])) == (j * gs, i * gs), (element, fx, fy, got)
        assert float(got["depth"]) == want, (element, fx, fy, got, want)
        assert f"{want:.3f} m" in text

    shot = tmp_path / "viewer.png"
    before = b.screenshot(shot)
    # Not blank: the three panels show varied content, and the RGB panel is the image.
    rgb_panel = _crop(before, _rect(b, "rgb"))
    depth_panel = _crop(before, _rect(b, "depth"))
    cloud = _crop(before, _rect(b, "cloud"))
    assert rgb_panel.std() > 10 and depth_panel.std() > 10
    shown = cv2.GaussianBlur(_crop(before, _rect(b, "rgb"), border=0), (0, 0), 2)
    ref = cv2.imread(str(DATA / "demo" / "rgb.png")).astype(np.float64)
    ref = cv2.resize(ref, shown.shape[1::-1], interpolation=cv2.INTER_AREA)
    ref = cv2.GaussianBlur(ref, (0, 0), 2)
    assert np.corrcoef(ref.ravel(), shown.ravel())[0, 1] > 0.95
    background = np.array([17, 14, 13])  # BGR of the canvas clear colour
    drawn = np.abs(cloud - background).sum(-1) > 30
    assert drawn.mean() > 0.2, f"only {drawn.mean():.1%} of the point-cloud canvas is drawn"

    # Dragging rotates, the wheel zooms: the view changes and so does the picture.
    x, y, cw, ch = _rect(b, "cloud")
    cx, cy = x + cw / 2, y + ch / 2
    frames = b.eval("window.unidepthViewer.frames")
    b.mouse("mousePressed", cx, cy, button="left", clickCount=1)
    for k in range(1, 9):
        b.mouse("mouseMoved", cx + 15 * k, cy + 3 * k, button="left", buttons=1)
    b.mouse("mouseReleased", cx + 120, cy + 24, button="left", clickCount=1)
    b.wait_for(f"window.unidepthViewer.frames > {frames}")
    view = b.eval("window.unidepthViewer.view")
    assert abs(view["yaw"]) > 0.5
    rotated = _crop(b.screenshot(tmp_path / "rotated.png"), (x, y, cw, ch))
    assert np.abs(rotated - cloud).mean() > 5
    frames = b.eval("window.unidepthViewer.frames")
    b.mouse("mouseWheel", cx, cy, deltaX=0, deltaY=400)
    b.wait_for(f"window.unidepthViewer.frames > {frames}")
    assert b.eval("window.unidepthViewer.view.dist") > 1.5 * view["dist"]
    zoomed = _crop(b.screenshot(), (x, y, cw, ch))
    assert np.abs(zoomed - rotated).mean() > 2

    assert b.problems() == [], b.problems()
    assert meta["files"]["depth_npy"] == "rgb_depth.npy"


def test_browser_check_catches_errors_and_requests(browser, tmp_path):
    """The checks above can fail: a page that logs an error and fetches a URL is reported."""
    bad = tmp_path / "bad.html"
    bad.write_text(
        "<!DOCTYPE html><html><head><link rel='icon' href='data:,'></head><body>"
        "<img src='http://127.0.0.1:9/x.png'><script>console.error('broken');"
        "undefined_function();</script></body></html>"
    )
    b = browser
    b.clear_events()
    b.open(bad.as_uri())
    problems = b.problems()
    assert any("console.error: broken" in p for p in problems), problems
    assert any("undefined_function" in p for p in problems), problems
    assert any("network request: http://127.0.0.1:9/x.png" in p for p in problems), problems
