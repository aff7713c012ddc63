"""A scene as one self-contained HTML file: open it from disk (``file://``), no server, no network.

:func:`write_scene_html` writes a :class:`~toolkit.viewer.content.ViewContent` as a single page:
the data as inline JSON (arrays as base64), the thumbnails as JPEG and the rendered views as PNG
data URIs, and a hand-written script (:data:`_SCRIPT`, no libraries) that draws a wireframe 3D view
on a ``<canvas>`` with its own perspective projection: the world axes (x red, y green, z blue), the
scene box, every camera as a frustum coloured by split with its thumbnail on the far rectangle,
the points, the mesh as a wireframe and the tag. Drag orbits about the content's centre, the wheel
zooms, a click on a thumbnail looks through that camera (its pose and vertical field of view) and
highlights its frustum; ``R`` or a double click goes back to the overview. The page sets
``window.TOOLKIT_SCENE`` (counts, the camera looked through, ``frustums_drawn`` counted by the
last draw) for tests.

Example:
    >>> import os, tempfile
    >>> import numpy as np
    >>> from toolkit.viewer.content import ViewCamera, ViewContent
    >>> K = np.array([[10.0, 0, 4], [0, 10.0, 4], [0, 0, 1]])
    >>> cam = ViewCamera("train/0000", "train", np.eye(4), K, 8, 8, np.zeros((8, 8, 3), np.uint8))
    >>> p = write_scene_html(os.path.join(tempfile.mkdtemp(), "scene.html"), ViewContent([cam], aabb=(-1, -1, -1, 1, 1, 1)))
    >>> p.name, p.stat().st_size < 100_000, "https://" in p.read_text()
    ('scene.html', True, False)
    >>> write_scene_html(p, ViewContent())
    Traceback (most recent call last):
    ...
    toolkit.errors.ToolkitError: nothing to show: the content has no cameras, box, points, mesh, tag or views
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path

import numpy as np

from .._atomic import atomic_open
from .._checks import check_aabb
from ..errors import ToolkitError
from .content import ViewContent, thumbnail

__all__ = ["write_scene_html", "MAX_POINTS", "MAX_EDGES"]

MAX_POINTS = 20000  # points drawn at most (a deterministic, evenly strided subset)
MAX_EDGES = 20000  # mesh edges drawn at most
JPEG_QUALITY = 80  # the thumbnails'
VIEW_MAX_PX = 512  # a rendered view's longer side in the page (larger ones are shrunk)
FRUSTUM_DEPTH = 0.1  # a frustum's depth, relative to the scene's radius


def write_scene_html(path, content: ViewContent, title: str = "toolkit scene") -> Path:
    """Write ``content`` as one self-contained HTML page at ``path`` (atomically) and return its path.

    Raises:
        ToolkitError: the content is empty, or a pose, intrinsics, box, mesh or tag is not finite.
        ValueError: an array has the wrong shape.
    """
    _check_content(content)
    payload = _payload(content, str(title))
    page = _page(payload, str(title))
    path = Path(path)
    with atomic_open(path, "w", encoding="utf-8") as fh:
        fh.write(page)
    return path


# ---------------------------------------------------------------- checks


def _check_content(content) -> None:
    if not isinstance(content, ViewContent):
        raise TypeError(f"write_scene_html takes a ViewContent, got {type(content).__name__}")
    c = content
    if not (c.cameras or c.aabb is not None or c.points is not None or c.mesh is not None
            or c.tag is not None or c.views):
        raise ToolkitError("nothing to show: the content has no cameras, box, points, mesh, tag or views")
    for cam in c.cameras:
        _check_camera(cam)
    if c.aabb is not None:
        try:
            check_aabb(np.asarray(c.aabb, dtype=np.float64))
        except (ValueError, TypeError) as e:
            raise ToolkitError(f"the scene box is not usable: {e}") from None
    up = np.asarray(c.up, dtype=np.float64)
    if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-9:
        raise ToolkitError(f"the world's up must be 3 finite numbers, not all zero, got {c.up!r}")


def _check_camera(cam) -> None:
    c2w, K = np.asarray(cam.c2w, dtype=np.float64), np.asarray(cam.K, dtype=np.float64)
    if c2w.shape not in ((4, 4), (3, 4)) or K.shape != (3, 3):
        raise ValueError(f"camera {cam.name}: c2w must be (4, 4) or (3, 4) and K (3, 3), got {c2w.shape} and {K.shape}")
    if not (np.isfinite(c2w).all() and np.isfinite(K).all()):
        raise ToolkitError(f"camera {cam.name}: its pose or intrinsics are not finite")
    if not (K[0, 0] > 0 and K[1, 1] > 0 and int(cam.height) > 0 and int(cam.width) > 0):
        raise ToolkitError(f"camera {cam.name}: focal lengths and image size must be positive, "
                           f"got fx={K[0, 0]}, fy={K[1, 1]}, {cam.width}x{cam.height}")


def _finite(name: str, a, shape_tail) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != len(shape_tail) + 1 or a.shape[1:] != tuple(shape_tail):
        raise ValueError(f"{name} must have shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.isfinite(a).all():
        raise ToolkitError(f"{name} holds values that are not finite")
    return a


# ---------------------------------------------------------------- payload


def _b64(a, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode("ascii")


def _rgb8(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[..., None]
    if img.ndim != 3 or img.shape[2] not in (1, 3, 4):
        raise ValueError(f"an image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {img.shape}")
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    return img


def _image_uri(image, fmt: str, longest: int) -> str:
    import cv2

    img = thumbnail(_rgb8(image), longest)[..., ::-1]  # RGB -> BGR for cv2
    params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY] if fmt == "jpeg" else []
    ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", np.ascontiguousarray(img), params)
    if not ok:
        raise ValueError(f"could not encode an image of shape {img.shape} as {fmt}")
    return f"data:image/{fmt};base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def _rounded(a) -> list:
    return [round(float(x), 6) for x in np.asarray(a, dtype=np.float64).ravel()]


def _camera_entry(cam, depth: float) -> dict:
    from ..viz import frustum_corners

    c2w = np.eye(4)
    c2w[:3] = np.asarray(cam.c2w, dtype=np.float64)[:3]
    K = np.asarray(cam.K, dtype=np.float64)
    corners = frustum_corners(c2w, K, int(cam.height), int(cam.width), depth)[0]
    thumb = None
    if cam.thumbnail is not None:
        thumb = _image_uri(cam.thumbnail, "jpeg", max(np.asarray(cam.thumbnail).shape[:2]))
    return {"name": str(cam.name), "split": str(cam.split), "c2w": _rounded(c2w[:3]),
            "fovy": float(2.0 * np.arctan(0.5 * int(cam.height) / K[1, 1])),
            "width": int(cam.width), "height": int(cam.height),
            "frustum": _rounded(np.concatenate([c2w[None, :3, 3], corners])), "thumb": thumb}


def _strided(n: int, most: int) -> np.ndarray:
    """Indices of an evenly spread, deterministic subset of at most ``most`` of ``range(n)``."""
    if n <= most:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, most).round().astype(np.int64))


def _points_entry(points):
    if points is None:
        return None
    xyz, rgb = points
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    rgb = np.full(xyz.shape, 200, np.uint8) if rgb is None else np.asarray(rgb).reshape(-1, 3)
    if len(rgb) != len(xyz):
        raise ValueError(f"points: {len(xyz)} positions but {len(rgb)} colours")
    if rgb.dtype != np.uint8:
        rgb = (np.clip(rgb.astype(np.float64), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    keep = np.isfinite(xyz).all(axis=1)  # a point that is not finite is not drawn
    xyz, rgb = xyz[keep], rgb[keep]
    idx = _strided(len(xyz), MAX_POINTS)
    return {"total": int(len(keep)), "n": int(len(idx)), "xyz": _b64(xyz[idx], "<f4"), "rgb": _b64(rgb[idx], "u1")}


def _mesh_edges(faces: np.ndarray) -> np.ndarray:
    """The mesh's unique undirected edges, ``(E, 2)`` sorted."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _mesh_entry(mesh):
    if mesh is None:
        return None
    vertices, faces, colours = (tuple(mesh) + (None,))[:3]
    v = _finite("mesh vertices", vertices, (3,))
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"mesh faces index vertices 0..{len(v) - 1}, got {f.min()}..{f.max()}")
    edges = _mesh_edges(f) if f.size else np.zeros((0, 2), np.int64)
    shown = edges[_strided(len(edges), MAX_EDGES)]
    used, inverse = np.unique(shown, return_inverse=True)
    entry = {"faces": int(len(f)), "edges_total": int(len(edges)), "edges": int(len(shown)),
             "vertices": _b64(v[used], "<f4"), "index": _b64(inverse.reshape(-1, 2), "<u4"), "rgb": None}
    if colours is not None:
        c = np.asarray(colours).reshape(-1, 3)
        if len(c) != len(v):
            raise ValueError(f"mesh: {len(v)} vertices but {len(c)} vertex colours")
        entry["rgb"] = _b64(c[used], "u1")
    return entry


def _views_entry(views) -> list:
    out = []
    for item in views:
        name, image = item
        h, w = _rgb8(image).shape[:2]
        out.append({"name": str(name), "src": _image_uri(image, "png", VIEW_MAX_PX), "width": int(w), "height": int(h)})
    return out


def _frame(content: ViewContent):
    """The centre and radius to orbit: the content's own (cameras and box), else the other geometry's."""
    if content.cameras or content.aabb is not None:
        return content.centre_and_radius()
    pts = []
    if content.points is not None:
        xyz = np.asarray(content.points[0], dtype=np.float64).reshape(-1, 3)
        pts.append(xyz[np.isfinite(xyz).all(axis=1)])
    if content.mesh is not None:
        pts.append(np.asarray(content.mesh[0], dtype=np.float64).reshape(-1, 3))
    if content.tag is not None:
        pts.append(_finite("tag corners", content.tag, (3,)))
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    if not len(pts):
        return np.zeros(3), 1.0
    centre = 0.5 * (pts.min(0) + pts.max(0))
    radius = float(np.linalg.norm(pts - centre, axis=1).max())
    return centre, radius if radius > 0 else 1.0


def _payload(content: ViewContent, title: str) -> dict:
    centre, radius = _frame(content)
    tag = None
    if content.tag is not None:
        tag = _rounded(_finite("tag corners", content.tag, (3,)).reshape(4, 3))
    up = np.asarray(content.up, dtype=np.float64)
    return {"title": title, "source": str(content.source), "centre": _rounded(centre), "radius": float(radius),
            "up": _rounded(up / np.linalg.norm(up)),
            "cameras": [_camera_entry(c, FRUSTUM_DEPTH * radius) for c in content.cameras],
            "aabb": None if content.aabb is None else _rounded(content.aabb),
            "points": _points_entry(content.points), "mesh": _mesh_entry(content.mesh), "tag": tag,
            "views": _views_entry(content.views)}


def _page(payload: dict, title: str) -> str:
    data = json.dumps(payload, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return (_PAGE.replace("@TITLE@", html.escape(title)).replace("@STYLE@", _STYLE)
            .replace("@DATA@", data).replace("@SCRIPT@", _SCRIPT))


# ---------------------------------------------------------------- the page

_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>@TITLE@</title>
<style>@STYLE@</style>
</head>
<body>
<header><h1>@TITLE@</h1><span id="source"></span></header>
<div id="stage"><canvas id="view" tabindex="0"></canvas><div id="legend"></div>
<div id="status"></div></div>
<section><h2>Cameras <small>(click one to look through it)</small></h2><div id="thumbs"></div></section>
<section id="views-section"><h2>Rendered views</h2><div id="views"></div></section>
<script type="application/json" id="scene-data">@DATA@</script>
<script>@SCRIPT@</script>
</body>
</html>
"""

_STYLE = """
body { margin: 0; background: #15171c; color: #ddd; font: 13px/1.4 system-ui, sans-serif; }
header { display: flex; align-items: baseline; gap: 1em; padding: 6px 12px; }
h1 { font-size: 18px; margin: 0; } h2 { font-size: 14px; margin: 6px 0; } small { color: #999; font-weight: normal; }
#source { color: #888; }
#stage { position: relative; height: 62vh; min-height: 300px; }
#view { width: 100%; height: 100%; display: block; cursor: grab; background: #0d0e12; outline: none; }
#legend { position: absolute; left: 10px; top: 8px; background: rgba(0,0,0,0.55); padding: 6px 9px;
  border-radius: 4px; pointer-events: none; }
#legend i { display: inline-block; width: 10px; height: 10px; margin-right: 5px; border-radius: 2px; }
#status { position: absolute; right: 10px; bottom: 8px; color: #aaa; background: rgba(0,0,0,0.55);
  padding: 3px 8px; border-radius: 4px; pointer-events: none; }
section { padding: 0 12px 6px; }
#thumbs { display: flex; flex-wrap: wrap; gap: 3px; max-height: 30vh; overflow-y: auto; }
#thumbs button { padding: 0; border: 2px solid #555; background: #222; cursor: pointer; line-height: 0; }
#thumbs button.sel { border-color: #ffff33 !important; box-shadow: 0 0 0 2px #ffff33; }
#thumbs img { height: 48px; display: block; }
#thumbs span { display: inline-block; line-height: 48px; padding: 0 4px; color: #ccc; font-size: 10px; }
#views { display: flex; flex-wrap: wrap; gap: 8px; }
figure { margin: 0; } figure img { height: 200px; width: auto; display: block; image-rendering: pixelated; } figcaption { color: #aaa; }
"""

_SCRIPT = r"""
(function () {
"use strict";
var S = JSON.parse(document.getElementById("scene-data").textContent);
var COLOURS = {train: "#33c3ff", val: "#ffa500", test: "#ff5fd2", other: "#d0d0d0"};
var HIGHLIGHT = "#ffff33", FOV0 = 50 * Math.PI / 180;
var T = window.TOOLKIT_SCENE = {cameras: S.cameras.length, frustums_drawn: 0, points: 0, points_total: 0,
  mesh_faces: 0, mesh_edges: 0, views: S.views.length, viewCamera: null, selected: null, mode: "orbit",
  draws: 0, ready: false};
var canvas = document.getElementById("view"), ctx = canvas.getContext("2d");
var W = 1, H = 1, C = S.centre, R = S.radius, NEAR = 0.01 * S.radius;

function sub(a, b) { return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]; }
function add(a, b) { return [a[0] + b[0], a[1] + b[1], a[2] + b[2]]; }
function mul(a, s) { return [a[0] * s, a[1] * s, a[2] * s]; }
function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function unit(a) { var n = Math.hypot(a[0], a[1], a[2]) || 1; return [a[0] / n, a[1] / n, a[2] / n]; }
function bytes(s) {
  var bin = atob(s), out = new Uint8Array(bin.length);
  for (var i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
  return out;
}
function triples(a) { var out = []; for (var i = 0; i + 2 < a.length; i += 3) out.push([a[i], a[i + 1], a[i + 2]]); return out; }
function rgb(c, i) { return "rgb(" + c[3 * i] + "," + c[3 * i + 1] + "," + c[3 * i + 2] + ")"; }
function groupBy(n, key) {  // Map colour -> indices, so each colour is set once per draw
  var m = new Map();
  for (var i = 0; i < n; i++) { var k = key(i); if (!m.has(k)) m.set(k, []); m.get(k).push(i); }
  return m;
}

// ---- the data, decoded once
var U = unit(S.up), a0 = Math.abs(U[0]) < 0.9 ? [1, 0, 0] : [0, 1, 0];
var E1 = unit(sub(a0, mul(U, dot(a0, U)))), E2 = cross(U, E1);
var cams = S.cameras.map(function (c) { return {src: c, f: triples(c.frustum), img: null}; });
var pts = null, mesh = null;
if (S.points) {
  var pxyz = new Float32Array(bytes(S.points.xyz).buffer), prgb = bytes(S.points.rgb);
  pts = {xyz: pxyz, groups: groupBy(S.points.n, function (i) { return rgb(prgb, i); })};
  T.points = S.points.n; T.points_total = S.points.total;
}
if (S.mesh) {
  var mv = new Float32Array(bytes(S.mesh.vertices).buffer), mi = new Uint32Array(bytes(S.mesh.index).buffer);
  var mc = S.mesh.rgb ? bytes(S.mesh.rgb) : null;
  mesh = {v: mv, e: mi, groups: groupBy(S.mesh.edges, function (i) { return mc ? rgb(mc, mi[2 * i]) : "#8a9aa0"; })};
  T.mesh_faces = S.mesh.faces; T.mesh_edges = S.mesh.edges;
}

// ---- the view: an orbit about the centre, or a camera's pose; rows r (right), d (down), f (forward)
var V = {};
function reset() {  // the overview: from above at an angle, as close as frames everything
  V = {mode: "orbit", yaw: -Math.PI / 3, pitch: 0.45, fovy: FOV0, dist: R};
  T.viewCamera = null; orbitPose();
  var ty = 0.9 * Math.tan(0.5 * FOV0), tx = ty * W / H, need = 0.2 * R;
  framePoints().forEach(function (p) {
    var q = sub(p, C), x = Math.abs(dot(V.r, q)), y = Math.abs(dot(V.d, q)), z = dot(V.f, q);
    need = Math.max(need, x / tx - z, y / ty - z, 2 * NEAR - z);
  });
  V.dist = need; orbitPose();
}
function framePoints() {  // what the overview must show: cameras, box and tag, else the points and mesh
  var out = [];
  cams.forEach(function (c) { out = out.concat(c.f); });
  if (S.aabb) for (var k = 0; k < 8; k++) out.push([S.aabb[(k & 1) ? 3 : 0], S.aabb[(k & 2) ? 4 : 1], S.aabb[(k & 4) ? 5 : 2]]);
  if (S.tag) out = out.concat(triples(S.tag));
  if (!out.length && pts) out = triples(pts.xyz);
  if (!out.length && mesh) out = triples(mesh.v);
  return out;
}
function orbitPose() {
  var cp = Math.cos(V.pitch), dir = add(mul(add(mul(E1, Math.cos(V.yaw)), mul(E2, Math.sin(V.yaw))), cp), mul(U, Math.sin(V.pitch)));
  V.eye = add(C, mul(dir, V.dist)); V.f = mul(dir, -1); V.r = unit(cross(V.f, U)); V.d = cross(V.f, V.r);
  T.mode = "orbit";
}
function lookThrough(i) {
  var m = cams[i].src.c2w;
  V = {mode: "camera", fovy: cams[i].src.fovy, eye: [m[3], m[7], m[11]],
       r: [m[0], m[4], m[8]], d: [m[1], m[5], m[9]], f: [m[2], m[6], m[10]]};
  T.mode = "camera"; T.viewCamera = cams[i].src.name; select(i); draw();
}
function toOrbit() {  // leave a camera's view for the orbit through where it stands
  if (V.mode === "orbit") return;
  var off = sub(V.eye, C), dist = Math.hypot(off[0], off[1], off[2]) || R, dir = mul(off, 1 / dist);
  V = {mode: "orbit", fovy: FOV0, dist: dist, pitch: Math.asin(Math.max(-1, Math.min(1, dot(dir, U)))),
       yaw: Math.atan2(dot(dir, E2), dot(dir, E1))};
  T.viewCamera = null; orbitPose();
}
function toView(p) { var q = sub(p, V.eye); return [dot(V.r, q), dot(V.d, q), dot(V.f, q)]; }
function focal() { return 0.5 * H / Math.tan(0.5 * V.fovy); }
function project(v, F) { return [0.5 * W + F * v[0] / v[2], 0.5 * H + F * v[1] / v[2]]; }
function nearCut(a, b) { var t = (NEAR - a[2]) / (b[2] - a[2]); return add(a, mul(sub(b, a), t)); }

// a segment in view coordinates, cut at the near plane; true when some of it lies on the canvas
function segment(a, b, F) {
  if (a[2] < NEAR && b[2] < NEAR) return false;
  if (a[2] < NEAR) a = nearCut(b, a); else if (b[2] < NEAR) b = nearCut(a, b);
  var p = project(a, F), q = project(b, F);
  ctx.moveTo(p[0], p[1]); ctx.lineTo(q[0], q[1]);
  return Math.max(p[0], q[0]) >= 0 && Math.min(p[0], q[0]) <= W && Math.max(p[1], q[1]) >= 0 && Math.min(p[1], q[1]) <= H;
}
function polyline(points, pairs, colour, width, F) {
  var v = points.map(toView), seen = false;
  ctx.beginPath();
  pairs.forEach(function (e) { seen = segment(v[e[0]], v[e[1]], F) || seen; });
  ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.stroke();
  return seen;
}

// ---- what is drawn
function drawMesh(F) {
  if (!mesh) return;
  ctx.lineWidth = 1;
  mesh.groups.forEach(function (idx, colour) {
    ctx.beginPath();
    idx.forEach(function (i) {
      var a = mesh.e[2 * i], b = mesh.e[2 * i + 1];
      segment(toView([mesh.v[3 * a], mesh.v[3 * a + 1], mesh.v[3 * a + 2]]),
              toView([mesh.v[3 * b], mesh.v[3 * b + 1], mesh.v[3 * b + 2]]), F);
    });
    ctx.strokeStyle = colour; ctx.stroke();
  });
}
function drawPoints(F) {
  if (!pts) return;
  pts.groups.forEach(function (idx, colour) {
    ctx.beginPath();
    idx.forEach(function (i) {
      var v = toView([pts.xyz[3 * i], pts.xyz[3 * i + 1], pts.xyz[3 * i + 2]]);
      if (v[2] < NEAR) return;
      var p = project(v, F);
      ctx.rect(p[0] - 1, p[1] - 1, 2, 2);
    });
    ctx.fillStyle = colour; ctx.fill();
  });
}
var BOX = [[0, 1], [1, 3], [3, 2], [2, 0], [4, 5], [5, 7], [7, 6], [6, 4], [0, 4], [1, 5], [2, 6], [3, 7]];
function drawFrame(F) {
  if (S.aabb) {
    var b = S.aabb, corners = [];
    for (var k = 0; k < 8; k++) corners.push([b[(k & 1) ? 3 : 0], b[(k & 2) ? 4 : 1], b[(k & 4) ? 5 : 2]]);
    polyline(corners, BOX, "#9a9a9a", 1, F);
  }
  if (S.tag) polyline(triples(S.tag), [[0, 1], [1, 2], [2, 3], [3, 0]], "#00ffaa", 2, F);
  var L = 0.25 * R;
  [[1, 0, 0, "#ff3b3b"], [0, 1, 0, "#3bff3b"], [0, 0, 1, "#3b7bff"]].forEach(function (a) {
    polyline([[0, 0, 0], [a[0] * L, a[1] * L, a[2] * L]], [[0, 1]], a[3], 2, F);
  });
}
// the image on the far rectangle: two triangles, each an affine map of the image
function drawThumb(cam, F, alpha) {
  var img = cam.img;
  if (!img || !img.complete || !img.naturalWidth) return;
  var v = cam.f.slice(1).map(toView);
  if (v.some(function (x) { return x[2] < NEAR; })) return;
  var p = v.map(function (x) { return project(x, F); }), w = img.naturalWidth, h = img.naturalHeight;
  ctx.globalAlpha = alpha;
  triangle(img, p[0], p[1], p[3], (p[1][0] - p[0][0]) / w, (p[1][1] - p[0][1]) / w, (p[3][0] - p[0][0]) / h, (p[3][1] - p[0][1]) / h, 0, 0);
  triangle(img, p[2], p[3], p[1], (p[2][0] - p[3][0]) / w, (p[2][1] - p[3][1]) / w, (p[2][0] - p[1][0]) / h, (p[2][1] - p[1][1]) / h, w, h);
  ctx.globalAlpha = 1;
}
function triangle(img, o, b, c, a11, a21, a12, a22, u, w) {
  ctx.save();
  ctx.beginPath(); ctx.moveTo(o[0], o[1]); ctx.lineTo(b[0], b[1]); ctx.lineTo(c[0], c[1]); ctx.closePath(); ctx.clip();
  ctx.transform(a11, a21, a12, a22, o[0] - a11 * u - a12 * w, o[1] - a21 * u - a22 * w);
  ctx.drawImage(img, 0, 0);
  ctx.restore();
}
var FRUSTUM = [[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1], [1, 5], [5, 2]];
function drawCameras(F) {
  var order = cams.map(function (c, i) { return [toView(c.f[0])[2], i]; }).sort(function (a, b) { return b[0] - a[0]; });
  order.forEach(function (o) { drawThumb(cams[o[1]], F, o[1] === T.selectedIndex && V.mode === "camera" ? 0.35 : 0.9); });
  var drawn = 0;
  cams.forEach(function (c, i) {
    if (i === T.selectedIndex) return;
    if (polyline(withTip(c.f), FRUSTUM, COLOURS[c.src.split] || COLOURS.other, 1.2, F)) drawn++;
  });
  if (T.selectedIndex != null && polyline(withTip(cams[T.selectedIndex].f), FRUSTUM, HIGHLIGHT, 3, F)) drawn++;
  return drawn;
}
function withTip(f) {  // a small triangle above the image's top edge says which way is up
  var mid = mul(add(f[1], f[2]), 0.5), upv = mul(sub(f[1], f[4]), 0.25);
  return f.concat([add(mid, upv)]);
}
function draw() {
  var dpr = window.devicePixelRatio || 1;
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.fillStyle = "#0d0e12"; ctx.fillRect(0, 0, W, H);
  var F = focal();
  drawMesh(F); drawPoints(F); drawFrame(F);
  T.frustums_drawn = drawCameras(F);
  T.draws++;
  document.getElementById("status").textContent = (V.mode === "camera" ? "looking through " + T.viewCamera : "orbit") +
    " \u00b7 " + T.frustums_drawn + " of " + T.cameras + " frustums in view";
}
var pending = false;
function requestDraw() { if (!pending) { pending = true; requestAnimationFrame(function () { pending = false; draw(); }); } }
function resize() {
  var rect = canvas.getBoundingClientRect(), dpr = window.devicePixelRatio || 1;
  W = Math.max(1, rect.width); H = Math.max(1, rect.height);
  canvas.width = Math.round(W * dpr); canvas.height = Math.round(H * dpr);
  draw();
}

// ---- the page around the canvas
function select(i) {
  T.selectedIndex = i; T.selected = cams[i].src.name;
  document.querySelectorAll("#thumbs button").forEach(function (b, j) { b.classList.toggle("sel", j === i); });
}
function buildThumbs() {
  var box = document.getElementById("thumbs");
  cams.forEach(function (c, i) {
    var b = document.createElement("button");
    b.title = c.src.name; b.style.borderColor = COLOURS[c.src.split] || COLOURS.other;
    if (c.src.thumb) { var im = document.createElement("img"); im.src = c.src.thumb; im.alt = c.src.name; b.appendChild(im); c.img = im; }
    else { var s = document.createElement("span"); s.textContent = c.src.name; b.appendChild(s); }
    b.addEventListener("click", function () { lookThrough(i); });
    box.appendChild(b);
  });
}
function buildViews() {
  var box = document.getElementById("views");
  if (!S.views.length) { document.getElementById("views-section").style.display = "none"; return; }
  S.views.forEach(function (v) {
    var fig = document.createElement("figure"), im = document.createElement("img"), cap = document.createElement("figcaption");
    im.src = v.src; im.alt = v.name; cap.textContent = v.name + " (" + v.width + "\u00d7" + v.height + ")";
    fig.appendChild(im); fig.appendChild(cap); box.appendChild(fig);
  });
}
function buildLegend() {
  var counts = {}, lines = [];
  S.cameras.forEach(function (c) { counts[c.split] = (counts[c.split] || 0) + 1; });
  Object.keys(counts).forEach(function (k) { lines.push([COLOURS[k] || COLOURS.other, k + " cameras: " + counts[k]]); });
  if (S.points) lines.push(["#dddddd", "points: " + S.points.n + (S.points.total > S.points.n ? " of " + S.points.total : "")]);
  if (S.mesh) lines.push(["#8a9aa0", "mesh: " + S.mesh.faces + " faces (" + S.mesh.edges + " of " + S.mesh.edges_total + " edges drawn)"]);
  if (S.aabb) lines.push(["#9a9a9a", "scene box"]);
  if (S.tag) lines.push(["#00ffaa", "tag"]);
  if (S.views.length) lines.push(["#555555", "rendered views: " + S.views.length]);
  var el = document.getElementById("legend");
  lines.forEach(function (l) {
    var row = document.createElement("div"), sw = document.createElement("i");
    sw.style.background = l[0]; row.appendChild(sw); row.appendChild(document.createTextNode(l[1])); el.appendChild(row);
  });
  var hint = document.createElement("div");
  hint.style.color = "#999"; hint.textContent = "drag: orbit \u00b7 wheel: zoom \u00b7 R / double-click: overview";
  el.appendChild(hint);
  document.getElementById("source").textContent = S.source;
}
function bindInput() {
  var drag = null;
  canvas.addEventListener("pointerdown", function (e) { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointerup", function () { drag = null; });
  canvas.addEventListener("pointermove", function (e) {
    if (!drag) return;
    var dx = e.clientX - drag[0], dy = e.clientY - drag[1];
    drag = [e.clientX, e.clientY]; toOrbit();
    V.yaw -= 0.006 * dx; V.pitch = Math.max(-1.55, Math.min(1.55, V.pitch + 0.006 * dy));
    orbitPose(); requestDraw();
  });
  canvas.addEventListener("wheel", function (e) {
    e.preventDefault(); toOrbit();
    V.dist = Math.max(0.02 * R, Math.min(50 * R, V.dist * Math.exp(0.0015 * e.deltaY)));
    orbitPose(); requestDraw();
  }, {passive: false});
  canvas.addEventListener("dblclick", function () { reset(); draw(); });
  window.addEventListener("keydown", function (e) {
    if (e.key === "r" || e.key === "R") { reset(); draw(); }
    if ((e.key === "]" || e.key === "[") && cams.length) {
      var i = T.selectedIndex == null ? 0 : (T.selectedIndex + (e.key === "]" ? 1 : cams.length - 1)) % cams.length;
      lookThrough(i);
    }
  });
  window.addEventListener("resize", resize);
}

buildThumbs(); buildViews(); buildLegend(); bindInput();
T.selectedIndex = null; T.lookThrough = lookThrough; T.reset = function () { reset(); draw(); };
var rect0 = canvas.getBoundingClientRect(); W = Math.max(1, rect0.width); H = Math.max(1, rect0.height);
reset(); resize();
var images = Array.prototype.slice.call(document.images);
Promise.all(images.map(function (im) { return im.decode ? im.decode().catch(function () {}) : Promise.resolve(); }))
  .then(function () { draw(); T.ready = true; });
})();
"""
