"""A self-contained interactive 3D view of one frame as a single HTML file: the points coloured by height, the
ground-truth boxes and the predicted boxes with their class and score, orbit (drag), pan (shift- or right-drag),
zoom (wheel), reset (double-click), a score slider and toggles; a start view may be given in the address
(`page.html#yaw=3.14&pitch=1.5&dist=60`). OpenPCDet's tools/visual_utils open an open3d / mayavi window,
which needs a display; this page opens in any browser, offline: the renderer is a small hand-written perspective
projection on a canvas 2D context, inlined with the data, and nothing is fetched at run time.

    from pcdet_trail.engine.viewer3d import save_viewer_html
    save_viewer_html("frame.html", points, gt_boxes=gt[:, :7], pred_boxes=boxes, pred_scores=scores,
                     pred_labels=labels, class_names=["Car", "Pedestrian", "Cyclist"])
"""
from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from pcdet_trail.utils.box_utils import boxes_to_corners_3d

PathLike = Union[str, Path]
GT_COLOR = "#00ff00"
PRED_COLORS = ("#ff3030", "#3090ff", "#ffa000", "#c040ff", "#00e0e0", "#ff60c0")
POINT_SCALE = 100.0  # points are stored as int16 centimetres (+-327 m), base64 in the page


def _encode_points(points: Optional[np.ndarray], max_points: int) -> str:
    """(N, 3+) points -> base64 of little-endian int16 centimetres (M, 3), M <= max_points (even subsample)."""
    if points is None or len(points) == 0:
        return ""
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(np.int64)]
    quantised = np.clip(np.round(pts * POINT_SCALE), -32767, 32767).astype("<i2")  # (M, 3)
    return base64.b64encode(quantised.tobytes()).decode("ascii")


def _box_records(boxes: Optional[np.ndarray], labels: Optional[Sequence[int]], scores: Optional[Sequence[float]],
                 class_names: Optional[Sequence[str]], is_gt: bool) -> List[Dict]:
    """One JSON-ready dict per box: its 8 corners (OpenPCDet's order), colour, caption and score."""
    if boxes is None or len(boxes) == 0:
        return []
    boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, np.asarray(boxes).shape[-1])
    corners = np.asarray(boxes_to_corners_3d(boxes[:, :7]))  # (N, 8, 3)
    labels = np.ones(len(boxes), dtype=np.int64) if labels is None else np.asarray(labels, dtype=np.int64)
    records = []
    for i in range(len(boxes)):
        label = int(labels[i])
        name = (class_names[label - 1] if 0 < label <= len(class_names) else "other") if class_names is not None \
            else str(label)
        score = None if scores is None else float(scores[i])
        caption = name if is_gt or score is None else f"{name} {score:.2f}"
        records.append({"c": np.round(corners[i], 3).tolist(), "color": GT_COLOR if is_gt else
                        PRED_COLORS[(label - 1) % len(PRED_COLORS)], "text": caption,
                        "score": 1.0 if score is None else score, "gt": is_gt})
    return records


def viewer_html(points: Optional[np.ndarray] = None, gt_boxes: Optional[np.ndarray] = None,
                pred_boxes: Optional[np.ndarray] = None, pred_labels: Optional[Sequence[int]] = None,
                pred_scores: Optional[Sequence[float]] = None, class_names: Optional[Sequence[str]] = None,
                gt_labels: Optional[Sequence[int]] = None, title: str = "pcdet-trail 3D view",
                score_thresh: float = 0.0, max_points: int = 60000) -> str:
    """The page as a string. points (N, 3+) LiDAR x, y, z; boxes (M, 7+) (x, y, z, dx, dy, dz, heading)."""
    data = {
        "points": _encode_points(points, max_points), "scale": POINT_SCALE,
        "boxes": _box_records(gt_boxes, gt_labels, None, class_names, True)
        + _box_records(pred_boxes, pred_labels, pred_scores, class_names, False),
        "scoreThresh": float(score_thresh),
        "legend": [{"text": "ground truth", "color": GT_COLOR}] + [
            {"text": f"pred {name}", "color": PRED_COLORS[i % len(PRED_COLORS)]}
            for i, name in enumerate(class_names or [])],
    }
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    return _PAGE.replace("__TITLE__", html.escape(title)).replace("__DATA__", payload)


def save_viewer_html(path: PathLike, points: Optional[np.ndarray] = None, gt_boxes: Optional[np.ndarray] = None,
                     pred_boxes: Optional[np.ndarray] = None, pred_labels: Optional[Sequence[int]] = None,
                     pred_scores: Optional[Sequence[float]] = None, class_names: Optional[Sequence[str]] = None,
                     gt_labels: Optional[Sequence[int]] = None, title: str = "pcdet-trail 3D view",
                     score_thresh: float = 0.0, max_points: int = 60000) -> Path:
    """Write the page of `viewer_html` to `path`; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(viewer_html(points, gt_boxes, pred_boxes, pred_labels, pred_scores, class_names, gt_labels,
                                title, score_thresh, max_points), encoding="utf-8")
    return path


# The page: a canvas, a small control bar and the renderer. Camera: orbit about a target point, z up, LiDAR
# frame (x forward, y left); points are splatted into an ImageData buffer, far to near, then the box edges and
# captions are stroked on top.
_PAGE = r"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>__TITLE__</title>
<style>
html,body{margin:0;height:100%;background:#111;color:#ddd;font:13px sans-serif;overflow:hidden}
#bar{position:absolute;left:8px;top:6px;background:rgba(0,0,0,.6);padding:4px 8px;border-radius:4px}
#bar label{margin-right:10px}#legend span{margin-right:10px;white-space:nowrap}
#help{position:absolute;left:8px;bottom:6px;color:#999;font-size:11px}
canvas{display:block;width:100%;height:100%;cursor:grab}
</style></head><body>
<canvas id="view"></canvas>
<div id="bar"><b>__TITLE__</b><br>
<label><input type="checkbox" id="showPoints" checked>points</label>
<label><input type="checkbox" id="showGt" checked>ground truth</label>
<label><input type="checkbox" id="showPred" checked>predictions</label>
<label>score &ge; <input type="range" id="score" min="0" max="1" step="0.01" style="width:90px">
<span id="scoreVal"></span></label><br><span id="legend"></span></div>
<div id="help">drag: orbit &middot; shift/right-drag: pan &middot; wheel: zoom &middot; double-click: reset</div>
<script>
"use strict";
const DATA = __DATA__;
const canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
function decodePoints(b64, scale) {
  if (!b64) return new Float32Array(0);
  const bin = atob(b64), bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  const q = new Int16Array(bytes.buffer), out = new Float32Array(q.length);
  for (let i = 0; i < q.length; i++) out[i] = q[i] / scale;
  return out;
}
const P = decodePoints(DATA.points, DATA.scale), NP = P.length / 3;
let zmin = Infinity, zmax = -Infinity;
for (let i = 0; i < NP; i++) { const z = P[3 * i + 2]; if (z < zmin) zmin = z; if (z > zmax) zmax = z; }
if (!(zmax > zmin)) { zmin = -2; zmax = 1; }
// colour by height: blue (low) -> cyan -> green -> yellow -> red (high), clipped to the 2..98 % range
function heightColor(t) {
  t = Math.max(0, Math.min(1, t));
  const stops = [[40, 80, 255], [0, 220, 255], [60, 230, 80], [255, 230, 0], [255, 60, 40]];
  const s = t * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(s)), f = s - i;
  return stops[i].map((v, k) => Math.round(v + f * (stops[i + 1][k] - v)));
}
const zs = Array.from({length: Math.min(NP, 5000)}, (_, j) => P[3 * Math.floor(j * NP / Math.min(NP, 5000)) + 2])
  .sort((a, b) => a - b);
const zlo = zs.length ? zs[Math.floor(0.02 * (zs.length - 1))] : zmin;
const zhi = zs.length ? zs[Math.floor(0.98 * (zs.length - 1))] : zmax;
const colors = new Uint8Array(NP * 3);
for (let i = 0; i < NP; i++) colors.set(heightColor((P[3 * i + 2] - zlo) / Math.max(zhi - zlo, 1e-3)), 3 * i);
// the initial camera looks over the scene's centre from behind (-x) and above
function sceneCenter() {
  const c = [0, 0, 0]; let n = 0;
  for (const b of DATA.boxes) for (const p of b.c) { c[0] += p[0]; c[1] += p[1]; c[2] += p[2]; n++; }
  if (n === 0) for (let i = 0; i < NP; i += 7) { c[0] += P[3 * i]; c[1] += P[3 * i + 1]; c[2] += P[3 * i + 2]; n++; }
  return n ? c.map(v => v / n) : [0, 0, 0];
}
const home = {target: sceneCenter(), yaw: Math.PI, pitch: 0.6, dist: 45};
home.target[2] = 0;
// a start view from the address, e.g. page.html#yaw=3.14&pitch=1.5&dist=60 (radians, metres)
for (const [k, v] of new URLSearchParams(location.hash.slice(1))) if (k in home && isFinite(+v)) home[k] = +v;
let cam = JSON.parse(JSON.stringify(home));
const scoreInput = document.getElementById("score");
scoreInput.value = DATA.scoreThresh;
const $ = id => document.getElementById(id);
$("legend").innerHTML = DATA.legend.map(l => '<span><b style="color:' + l.color + '">&#9632;</b> ' + l.text + "</span>")
  .join("");
function basis() {
  const cp = Math.cos(cam.pitch), eye = [cam.target[0] + cam.dist * cp * Math.cos(cam.yaw),
    cam.target[1] + cam.dist * cp * Math.sin(cam.yaw), cam.target[2] + cam.dist * Math.sin(cam.pitch)];
  const f = [cam.target[0] - eye[0], cam.target[1] - eye[1], cam.target[2] - eye[2]];
  const fl = Math.hypot(f[0], f[1], f[2]); f[0] /= fl; f[1] /= fl; f[2] /= fl;
  let r = [f[1], -f[0], 0]; const rl = Math.hypot(r[0], r[1]) || 1; r = [r[0] / rl, r[1] / rl, 0];
  const u = [r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2], r[0] * f[1] - r[1] * f[0]];
  return {eye, f, r, u};
}
function draw() {
  const w = canvas.width = canvas.clientWidth * (window.devicePixelRatio || 1);
  const h = canvas.height = canvas.clientHeight * (window.devicePixelRatio || 1);
  const {eye, f, r, u} = basis(), focal = 0.9 * Math.max(w, h), cx = w / 2, cy = h / 2, near = 0.5;
  const project = (x, y, z) => {
    const dx = x - eye[0], dy = y - eye[1], dz = z - eye[2], zc = dx * f[0] + dy * f[1] + dz * f[2];
    if (zc < near) return null;
    return [cx + focal * (dx * r[0] + dy * r[1] + dz * r[2]) / zc, cy - focal * (dx * u[0] + dy * u[1] + dz * u[2]) / zc, zc];
  };
  ctx.fillStyle = "#111"; ctx.fillRect(0, 0, w, h);
  if ($("showPoints").checked && NP) {
    const img = ctx.getImageData(0, 0, w, h), px = img.data, size = Math.max(1, Math.round(w / 700));
    for (let i = 0; i < NP; i++) {
      const s = project(P[3 * i], P[3 * i + 1], P[3 * i + 2]);
      if (!s) continue;
      const x0 = Math.round(s[0]), y0 = Math.round(s[1]);
      for (let oy = 0; oy < size; oy++) for (let ox = 0; ox < size; ox++) {
        const x = x0 + ox, y = y0 + oy;
        if (x < 0 || y < 0 || x >= w || y >= h) continue;
        const k = 4 * (y * w + x);
        px[k] = colors[3 * i]; px[k + 1] = colors[3 * i + 1]; px[k + 2] = colors[3 * i + 2]; px[k + 3] = 255;
      }
    }
    ctx.putImageData(img, 0, 0);
  }
  const thresh = parseFloat(scoreInput.value);
  $("scoreVal").textContent = thresh.toFixed(2);
  const edges = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7],
    [0, 5], [1, 4]];  // the last two cross the front (+heading) face
  ctx.lineWidth = Math.max(2, Math.round(w / 400)); ctx.font = Math.max(11, Math.round(w / 70)) + "px sans-serif";
  let drawn = 0;
  for (const b of DATA.boxes) {
    if (b.gt ? !$("showGt").checked : (!$("showPred").checked || b.score < thresh)) continue;
    const s = b.c.map(p => project(p[0], p[1], p[2]));
    ctx.strokeStyle = b.color; ctx.beginPath();
    for (const [a, c] of edges) if (s[a] && s[c]) { ctx.moveTo(s[a][0], s[a][1]); ctx.lineTo(s[c][0], s[c][1]); }
    ctx.stroke();
    const at = b.gt ? s[2] : s[4];  // GT captions under a bottom corner, predictions above a top corner
    if (at) { ctx.fillStyle = b.color; ctx.fillText(b.text, at[0] + 3, at[1] + (b.gt ? 14 : -3)); }
    drawn++;
  }
  canvas.dataset.boxesDrawn = drawn;
}
let drag = null;
canvas.addEventListener("contextmenu", e => e.preventDefault());
canvas.addEventListener("pointerdown", e => {
  drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("pointermove", e => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) {
    const {r, u} = basis(), k = cam.dist / 600;
    for (let i = 0; i < 3; i++) cam.target[i] += k * (-dx * r[i] + dy * u[i]);
  } else {
    cam.yaw -= dx * 0.008; cam.pitch = Math.max(-0.1, Math.min(1.55, cam.pitch + dy * 0.008));
  }
  draw();
});
canvas.addEventListener("wheel", e => {
  e.preventDefault(); cam.dist = Math.max(2, Math.min(400, cam.dist * Math.exp(e.deltaY * 0.001))); draw();
}, {passive: false});
canvas.addEventListener("dblclick", () => { cam = JSON.parse(JSON.stringify(home)); draw(); });
for (const id of ["showPoints", "showGt", "showPred", "score"]) $(id).addEventListener("input", draw);
window.addEventListener("resize", draw);
draw();
</script></body></html>
"""
