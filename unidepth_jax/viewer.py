"""A self-contained HTML viewer of one prediction: RGB, depth with a readout, 3D point cloud.

`write_viewer` writes one `.html` file that needs nothing else: no network, no CDN, the
JavaScript inline and the data embedded (base64). It shows

* the RGB and the colourised depth (TURBO on inverse depth, as `_depth_color.png`, with its
  legend); moving the pointer over either shows the pixel and its depth in metres, the
  float32 value of `_depth.npy` at that pixel (printed to the millimetre);
* the point cloud in WebGL (every s-th pixel per axis, so at most `max_points` points; the
  page states how many), rotated by dragging, panned by right- or shift-dragging, zoomed with
  the wheel, reset by double-clicking. It opens from the camera's own viewpoint, with the
  vertical field of view of the K used, so it first looks like the photo.

Images above `max_pixels` are embedded on a grid of every s-th pixel per axis (the readout
then names the original pixel it shows); below it the depth is embedded whole, at full
float32 precision. The page exposes `window.unidepthViewer` (ready, webgl, points, frames
drawn, view) for tests (`tests/test_viewer.py` drives it in headless Chromium).
"""

from __future__ import annotations

import base64
import html
import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from unidepth_jax.viz import colorize, depth_range, legend

DEFAULT_MAX_POINTS = 200_000
DEFAULT_MAX_PIXELS = 1_000_000


def grid_stride(h: int, w: int, max_cells: int) -> int:
    """Smallest stride s >= 1 with ceil(h / s) * ceil(w / s) <= max_cells."""
    if max_cells < 1:
        raise ValueError(f"max_cells must be >= 1, got {max_cells}")
    s = max(1, math.floor(math.sqrt(h * w / max_cells)))
    while -(-h // s) * -(-w // s) > max_cells:
        s += 1
    return s


def _b64(data: bytes | np.ndarray) -> str:
    if isinstance(data, np.ndarray):
        data = np.ascontiguousarray(data).tobytes()
    return base64.b64encode(data).decode("ascii")


def _encode(ext: str, img: np.ndarray, params: tuple = ()) -> bytes:
    ok, buf = cv2.imencode(ext, img, list(params))
    if not ok:
        raise ValueError(f"cv2 could not encode a {ext} image of shape {img.shape}")
    return buf.tobytes()


def viewer_html(
    rgb8: np.ndarray,
    depth: np.ndarray,
    points: np.ndarray,
    intrinsics: np.ndarray,
    max_points: int = DEFAULT_MAX_POINTS,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    title: str = "",
    info: dict[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """The page for RGB (H, W, 3) uint8, depth (H, W) metres, points (H, W, 3), K (3, 3).

    Returns (html text, stats: points shown, valid pixels, point and grid strides).
    """
    rgb8 = np.asarray(rgb8, np.uint8)
    depth = np.asarray(depth, np.float32)
    points = np.asarray(points, np.float32)
    h, w = depth.shape
    if rgb8.shape != (h, w, 3) or points.shape != (h, w, 3):
        raise ValueError(
            f"viewer needs rgb (H, W, 3), depth (H, W), points (H, W, 3) of one size; got "
            f"{rgb8.shape}, {depth.shape}, {points.shape}"
        )
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    valid = np.isfinite(depth) & (depth > 0)
    # Little-endian float32 (what JavaScript's Float32Array reads on every browser platform).
    depth_le = np.where(valid, depth, 0.0).astype("<f4")

    gs = grid_stride(h, w, max_pixels)
    g_depth, g_valid = depth_le[::gs, ::gs], valid[::gs, ::gs]
    lo, hi = depth_range(depth, valid)
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb8[::gs, ::gs]), cv2.COLOR_RGB2BGR)
    depth_png = _encode(".png", colorize(g_depth, g_valid, lo, hi))
    rgb_jpg = _encode(".jpg", bgr, (cv2.IMWRITE_JPEG_QUALITY, 92))
    legend_png = _encode(".png", legend(256, lo, hi))

    ps = grid_stride(h, w, max_points)
    sel = np.zeros_like(valid)
    sel[::ps, ::ps] = valid[::ps, ::ps]
    xyz = points[sel].astype("<f4")
    cols = rgb8[sel].astype(np.uint8)
    z_centre = float(np.median(xyz[:, 2])) if len(xyz) else 1.0
    K = np.asarray(intrinsics, np.float64)
    stats = {
        "points": int(len(xyz)),
        "valid_pixels": int(valid.sum()),
        "point_stride": ps,
        "max_points": int(max_points),
        "grid_stride": gs,
        "grid": [int(g_depth.shape[0]), int(g_depth.shape[1])],
    }
    meta = dict(
        stats,
        image=[h, w],
        fy=float(K[1, 1]),
        z_centre=z_centre,
        depth_range_m=[lo, hi] if np.isfinite(lo) else None,
        info=info or {},
    )
    rows = "".join(
        f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
        for k, v in (info or {}).items()
    )
    text = (
        _TEMPLATE.replace("%TITLE%", html.escape(title or "UniDepth prediction"))
        .replace("%INFO_ROWS%", rows)
        .replace(
            "%SUMMARY%",
            html.escape(
                f"{h}x{w} image; {stats['points']:,} points shown of {stats['valid_pixels']:,} "
                f"valid pixels (every {ps}{'th' if ps > 1 else ''} pixel per axis, at most "
                f"{max_points:,})"
                + (f"; images and depth embedded every {gs}th pixel" if gs > 1 else "")
            ),
        )
        .replace("%META%", json.dumps(meta).replace("</", "<\\/"))
        .replace("%RGB%", "data:image/jpeg;base64," + _b64(rgb_jpg))
        .replace("%DEPTH_PNG%", "data:image/png;base64," + _b64(depth_png))
        .replace("%LEGEND%", "data:image/png;base64," + _b64(legend_png))
        .replace("%DEPTH_F32%", _b64(g_depth))
        .replace("%XYZ%", _b64(xyz))
        .replace("%COLORS%", _b64(cols))
        .replace("%SCRIPT%", _SCRIPT)
    )
    return text, stats


def write_viewer(
    path: str | Path,
    rgb8: np.ndarray,
    depth: np.ndarray,
    points: np.ndarray,
    intrinsics: np.ndarray,
    max_points: int = DEFAULT_MAX_POINTS,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    title: str = "",
    info: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write the viewer page (see module doc) to `path`; returns its stats."""
    text, stats = viewer_html(
        rgb8, depth, points, intrinsics, max_points, max_pixels, title=title, info=info
    )
    Path(path).write_text(text, encoding="utf-8")
    return stats


_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<link rel="icon" href="data:,">
<title>%TITLE%</title>
<style>
  body { margin: 0; padding: 12px 16px; background: #1b1d22; color: #dde;
         font: 14px/1.4 sans-serif; }
  h1 { font-size: 17px; margin: 0 0 4px; font-weight: 600; }
  .sub { color: #99a; margin-bottom: 10px; }
  .row { display: flex; gap: 12px; align-items: flex-start; flex-wrap: wrap; }
  figure { margin: 0; position: relative; }
  figcaption { color: #99a; font-size: 12px; margin-bottom: 3px; }
  .map { display: block; width: 420px; height: auto; image-rendering: pixelated;
          cursor: crosshair; }
  .legend { display: block; height: 100%; max-height: 320px; }
  .mark { position: absolute; width: 9px; height: 9px; margin: -5px 0 0 -5px;
          border: 1px solid #fff; border-radius: 50%; pointer-events: none; display: none;
          box-shadow: 0 0 2px #000; }
  #readout { font: 15px monospace; margin: 8px 0 12px; min-height: 20px; color: #fff; }
  #cloud { display: block; width: 860px; height: 480px; background: #0d0e11; border: 1px solid #333;
           cursor: grab; touch-action: none; }
  #nogl { color: #f99; display: none; }
  table { border-collapse: collapse; font-size: 12px; color: #aab; margin-top: 8px; }
  th { text-align: left; padding-right: 10px; font-weight: normal; color: #778; }
</style>
</head>
<body>
<h1>%TITLE%</h1>
<div class="sub">%SUMMARY%</div>
<div class="row">
  <figure><figcaption>RGB</figcaption>
    <img id="rgb" class="map" alt="RGB" src="%RGB%"><div class="mark" id="mark-rgb"></div></figure>
  <figure><figcaption>depth (pointer: metres)</figcaption>
    <img id="depth" class="map" alt="depth" src="%DEPTH_PNG%">
    <div class="mark" id="mark-depth"></div></figure>
  <figure><figcaption>&nbsp;</figcaption><img class="legend" alt="legend" src="%LEGEND%"></figure>
</div>
<div id="readout">move the pointer over the images</div>
<figure><figcaption>point cloud: drag to rotate, right- or shift-drag to pan, wheel to zoom,
  double-click to reset</figcaption>
  <canvas id="cloud" width="860" height="480"></canvas>
  <div id="nogl">WebGL is not available in this browser: the point cloud cannot be shown.</div>
</figure>
<table>%INFO_ROWS%</table>
<script type="application/json" id="meta">%META%</script>
<script type="text/plain" id="depth-f32">%DEPTH_F32%</script>
<script type="text/plain" id="xyz">%XYZ%</script>
<script type="text/plain" id="colors">%COLORS%</script>
<script>
%SCRIPT%
</script>
</body>
</html>
"""

_SCRIPT = r"""
"use strict";
(function () {
  const state = { ready: false, webgl: false, points: 0, frames: 0, view: null };
  window.unidepthViewer = state;
  const meta = JSON.parse(document.getElementById("meta").textContent);

  function bytes(id) {
    const s = atob(document.getElementById(id).textContent.trim());
    const b = new Uint8Array(s.length);
    for (let i = 0; i < s.length; i++) b[i] = s.charCodeAt(i);
    return b;
  }

  // --- Depth readout under the pointer -------------------------------------------------
  const [gh, gw] = meta.grid;
  const depth = new Float32Array(bytes("depth-f32").buffer);
  const readout = document.getElementById("readout");
  const maps = [document.getElementById("rgb"), document.getElementById("depth")];
  const marks = [document.getElementById("mark-rgb"), document.getElementById("mark-depth")];

  function probe(img, ev) {
    const r = img.getBoundingClientRect();
    const j = Math.floor(((ev.clientX - r.left) / r.width) * gw);
    const i = Math.floor(((ev.clientY - r.top) / r.height) * gh);
    if (i < 0 || j < 0 || i >= gh || j >= gw) return;
    const d = depth[i * gw + j];
    const u = j * meta.grid_stride, v = i * meta.grid_stride;
    readout.dataset.u = u;
    readout.dataset.v = v;
    readout.dataset.depth = d;
    readout.textContent = "pixel (x " + u + ", y " + v + "): " +
      (d > 0 ? d.toFixed(3) + " m" : "no depth");
    maps.forEach(function (m, k) {
      marks[k].style.display = "block";
      marks[k].style.left = (m.offsetLeft + ((j + 0.5) / gw) * m.clientWidth) + "px";
      marks[k].style.top = (m.offsetTop + ((i + 0.5) / gh) * m.clientHeight) + "px";
    });
  }
  maps.forEach(function (m) { m.addEventListener("mousemove", function (ev) { probe(m, ev); }); });

  // --- Point cloud ---------------------------------------------------------------------
  const canvas = document.getElementById("cloud");
  const gl = canvas.getContext("webgl", { antialias: false });
  if (!gl) {
    document.getElementById("nogl").style.display = "block";
    state.ready = true;
    return;
  }
  state.webgl = true;
  const xyz = new Float32Array(bytes("xyz").buffer);
  const colors = bytes("colors");
  const n = xyz.length / 3;
  state.points = n;

  function shader(type, src) {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
    return s;
  }
  const prog = gl.createProgram();
  // Camera frame (x right, y down, z forward) -> GL eye convention (y up, z backward).
  gl.attachShader(prog, shader(gl.VERTEX_SHADER,
    // Splats as wide as their pixel's footprint (size = footprint at unit depth ratio).
    "attribute vec3 p; attribute vec3 c; uniform mat4 m; uniform float size; varying vec3 vc;" +
    "void main() { gl_Position = m * vec4(p.x, -p.y, -p.z, 1.0);" +
    " gl_PointSize = clamp(size * p.z / max(gl_Position.w, 1e-6), 1.0, 48.0); vc = c; }"));
  gl.attachShader(prog, shader(gl.FRAGMENT_SHADER,
    "precision mediump float; varying vec3 vc; void main() { gl_FragColor = vec4(vc, 1.0); }"));
  gl.linkProgram(prog);
  gl.useProgram(prog);
  function attribute(name, data, size, type, normalized) {
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, data, gl.STATIC_DRAW);
    const loc = gl.getAttribLocation(prog, name);
    gl.enableVertexAttribArray(loc);
    gl.vertexAttribPointer(loc, size, type, normalized, 0, 0);
  }
  attribute("p", xyz, 3, gl.FLOAT, false);
  attribute("c", colors, 3, gl.UNSIGNED_BYTE, true);
  const uM = gl.getUniformLocation(prog, "m");
  const uSize = gl.getUniformLocation(prog, "size");
  gl.enable(gl.DEPTH_TEST);

  function perspective(fovy, aspect, near, far) {
    const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
    return [f / aspect, 0, 0, 0, 0, f, 0, 0,
            0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0];
  }
  function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
  function cross(a, b) {
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
  }
  function norm(a) {
    const l = Math.hypot(a[0], a[1], a[2]) || 1;
    return [a[0] / l, a[1] / l, a[2] / l];
  }
  function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
  function lookAt(eye, target) {
    const z = norm(sub(eye, target)), x = norm(cross([0, 1, 0], z)), y = cross(z, x);
    return [x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
            -dot(x, eye), -dot(y, eye), -dot(z, eye), 1];
  }
  function mul(a, b) {  // column-major a * b
    const o = new Array(16).fill(0);
    for (let c = 0; c < 4; c++) for (let r = 0; r < 4; r++)
      for (let k = 0; k < 4; k++) o[c * 4 + r] += a[k * 4 + r] * b[c * 4 + k];
    return o;
  }

  // Orbit about a target point; the initial eye is the camera's own centre.
  const zc = meta.z_centre > 0 ? meta.z_centre : 1;
  const fovy = 2 * Math.atan(meta.image[0] / (2 * meta.fy));
  const view = {};
  function reset() {
    view.target = [0, 0, -zc];
    view.yaw = 0;
    view.pitch = 0;
    view.dist = zc;
  }
  reset();
  state.view = view;
  let pending = false;
  function draw() {
    pending = false;
    const dpr = window.devicePixelRatio || 1;
    const w = Math.round(canvas.clientWidth * dpr), h = Math.round(canvas.clientHeight * dpr);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    gl.viewport(0, 0, w, h);
    gl.clearColor(0.05, 0.055, 0.067, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const cp = Math.cos(view.pitch);
    const eye = [view.target[0] + view.dist * Math.sin(view.yaw) * cp,
                 view.target[1] + view.dist * Math.sin(view.pitch),
                 view.target[2] + view.dist * Math.cos(view.yaw) * cp];
    const proj = perspective(fovy, w / h, zc * 1e-3, zc * 1e3);
    gl.uniformMatrix4fv(uM, false, new Float32Array(mul(proj, lookAt(eye, view.target))));
    // One point per (strided) pixel covers h * stride / H screen pixels seen from the camera.
    gl.uniform1f(uSize, Math.max(1.0, (1.15 * h * meta.point_stride) / meta.image[0]));
    gl.drawArrays(gl.POINTS, 0, n);
    state.frames += 1;
  }
  function redraw() { if (!pending) { pending = true; requestAnimationFrame(draw); } }

  let drag = null;
  canvas.addEventListener("contextmenu", function (ev) { ev.preventDefault(); });
  canvas.addEventListener("mousedown", function (ev) {
    drag = { x: ev.clientX, y: ev.clientY, pan: ev.button === 2 || ev.shiftKey };
    canvas.style.cursor = "grabbing";
    ev.preventDefault();
  });
  window.addEventListener("mouseup", function () { drag = null; canvas.style.cursor = "grab"; });
  window.addEventListener("mousemove", function (ev) {
    if (!drag) return;
    const dx = ev.clientX - drag.x, dy = ev.clientY - drag.y;
    drag.x = ev.clientX;
    drag.y = ev.clientY;
    if (drag.pan) {
      // Move the target in the view plane, by the distance one pixel spans at the target.
      const k = (2 * view.dist * Math.tan(fovy / 2)) / canvas.clientHeight;
      const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw);
      view.target[0] -= dx * k * cy;
      view.target[2] += dx * k * sy;
      view.target[1] += dy * k;
    } else {
      view.yaw -= dx * 0.008;
      view.pitch = Math.max(-1.5, Math.min(1.5, view.pitch + dy * 0.008));
    }
    redraw();
  });
  canvas.addEventListener("wheel", function (ev) {
    ev.preventDefault();
    view.dist = Math.max(zc * 1e-3, view.dist * Math.exp(ev.deltaY * 0.0015));
    redraw();
  }, { passive: false });
  canvas.addEventListener("dblclick", function () { reset(); redraw(); });
  window.addEventListener("resize", redraw);
  draw();
  state.ready = true;
})();
"""
