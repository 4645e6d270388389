"""Live region overlay in the sequencer preview.

A draw handler on ``SpaceSequenceEditor`` ('PREVIEW', 'POST_VIEW') draws, for every
visible generated strip, the current frame's region ellipses read from the job's
``regions.json``, following the strip's transform (offset, scale, rotation, origin,
flips).  The preview's view space is render-resolution pixels centred on the origin,
y up: pixel (c, r) of a W x H image shown untransformed sits at
(c + 0.5 - W/2, H/2 - (r + 0.5)).

The geometry is plain Python (tested headless); the GPU part runs only in the UI:
shaders are made lazily inside the callback, it never draws in background mode, and
it never raises (an error is printed once).
"""
from __future__ import annotations

import math
import os

import bpy

from ..core.errors import AngieInputError
from ..core.overlay import palette
from ..core.regions_file import read_regions
from . import compat
from .properties import TAG_DIR, TAG_ROLE

N_SIGMA = 1.0          # the same contour as core.overlay.draw_regions (1 sigma)
SEGMENTS = 48

_handle = None
_shader = None
_warned = set()
_cache: dict[str, tuple] = {}     # path -> ((mtime_ns, size), data)


# --------------------------------------------------------------------------- regions
def load_regions(path: str) -> dict | None:
    """regions.json, cached per file (mtime, size); None when unreadable."""
    try:
        st = os.stat(path)
    except OSError:
        _cache.pop(path, None)
        return None
    key = (st.st_mtime_ns, st.st_size)
    hit = _cache.get(path)
    if hit is not None and hit[0] == key:
        return hit[1]
    try:
        data = read_regions(path)
    except AngieInputError:
        data = None
    if len(_cache) > 16:
        _cache.clear()
    _cache[path] = (key, data)
    return data


def clear_cache() -> None:
    _cache.clear()


# --------------------------------------------------------------------------- geometry
def ellipse_points(mu, cov, n_sigma: float = N_SIGMA, segments: int = SEGMENTS) -> list:
    """Closed outline of {x : (x - mu)^T C^-1 (x - mu) = n_sigma^2} in image pixels
    (segments points, the last joins the first); [] for a degenerate covariance."""
    cxx, cxy = float(cov[0][0]), 0.5 * (float(cov[0][1]) + float(cov[1][0]))
    cyy = float(cov[1][1])
    if not all(math.isfinite(v) for v in (cxx, cxy, cyy, float(mu[0]), float(mu[1]))):
        return []
    # eigen-decomposition of the symmetric 2x2 covariance
    tr, det = cxx + cyy, cxx * cyy - cxy * cxy
    if det <= 0 or cxx <= 0 or cyy <= 0:
        return []
    disc = math.sqrt(max(tr * tr / 4.0 - det, 0.0))
    l1, l2 = tr / 2.0 + disc, tr / 2.0 - disc
    if l2 <= 0:
        return []
    theta = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
    a, b = n_sigma * math.sqrt(l1), n_sigma * math.sqrt(l2)
    ct, st = math.cos(theta), math.sin(theta)
    pts = []
    for i in range(segments):
        t = 2.0 * math.pi * i / segments
        x, y = a * math.cos(t), b * math.sin(t)
        pts.append((float(mu[0]) + ct * x - st * y, float(mu[1]) + st * x + ct * y))
    return pts


def strip_transform(strip) -> dict:
    t = strip.transform
    origin = tuple(t.origin) if hasattr(t, "origin") else (0.5, 0.5)
    return {"offset": (t.offset_x, t.offset_y), "scale": (t.scale_x, t.scale_y),
            "rotation": t.rotation, "origin": origin,
            "flip": (bool(getattr(strip, "use_flip_x", False)),
                     bool(getattr(strip, "use_flip_y", False)))}


def image_to_view(points, width: int, height: int, xf: dict) -> list:
    """Image pixels (x right, y down, origin top-left of a width x height image) to the
    preview's view space, through a strip transform (see ``strip_transform``): the image
    is centred on the render, flipped, then scaled and rotated about its origin point,
    then offset."""
    ox, oy = xf.get("origin", (0.5, 0.5))
    sx, sy = xf.get("scale", (1.0, 1.0))
    dx, dy = xf.get("offset", (0.0, 0.0))
    rot = xf.get("rotation", 0.0)
    fx, fy = xf.get("flip", (False, False))
    px, py = (ox - 0.5) * width, (oy - 0.5) * height      # pivot, centred coordinates
    cr, sr = math.cos(rot), math.sin(rot)
    out = []
    for x, y in points:
        qx, qy = x - width / 2.0, height / 2.0 - y
        if fx:
            qx = -qx
        if fy:
            qy = -qy
        ux, uy = (qx - px) * sx, (qy - py) * sy
        out.append((px + cr * ux - sr * uy + dx, py + sr * ux + cr * uy + dy))
    return out


def frame_index(strip, frame: int) -> int | None:
    """Index into the generated sequence shown at scene frame ``frame`` (None outside
    the strip's visible range)."""
    if not (strip.frame_final_start <= frame < strip.frame_final_end):
        return None
    return int(frame - round(strip.frame_start))


def regions_file(strip) -> str:
    given = strip.get(TAG_DIR, "")
    if not given:
        return ""
    return os.path.join(bpy.path.abspath(given), "regions.json")


def strip_lines(strip, frame: int, fit_scale: float = 1.0) -> list[list[tuple]]:
    """View-space polylines (one per region) of ``strip`` at ``frame``."""
    return [pts for _, pts in strip_regions(strip, frame)]


def _curve_frame(strip, idx: int):
    """The frame's regions from the strip's region curves (the edited motion), or None
    when the strip has none (operators/motion.py keys them)."""
    size = strip.get("angie_size")
    if not strip.get("angie_regions") or size is None:
        return None
    from ..core.motion_file import props_to_frame
    from ..operators.motion import frame_props
    props = frame_props(strip.id_data, strip, idx)
    return None if props is None else (props_to_frame(props), int(size[0]), int(size[1]))


def strip_regions(strip, frame: int) -> list[tuple[int, list[tuple]]]:
    """(region index, view-space polyline) of ``strip`` at ``frame``: from its region
    curves when it has them, else from the job's regions.json."""
    idx = frame_index(strip, frame)
    if idx is None:
        return []
    cf = _curve_frame(strip, idx)
    if cf is not None:
        rec, w, h = cf
        xf = strip_transform(strip)
        return [(k, image_to_view(pts, w, h, xf)) for k, (mu, cov) in enumerate(zip(rec["mu"], rec["cov"]))
                if (pts := ellipse_points(mu, cov))]
    data = load_regions(regions_file(strip))
    if not data:
        return []
    frames = data["frames"]
    if not 0 <= idx < len(frames):
        return []
    w, h = int(data.get("width", 0)), int(data.get("height", 0))
    if w < 1 or h < 1:
        return []
    rec = frames[idx]
    xf = strip_transform(strip)
    lines = []
    for k, (mu, cov) in enumerate(zip(rec.get("mu", []), rec.get("cov", []))):
        pts = ellipse_points(mu, cov)
        if pts:
            lines.append((k, image_to_view(pts, w, h, xf)))
    return lines


def region_state(strip, is_active: bool) -> tuple[set, int | None]:
    """(regions hidden in the strip's Regions list, the region to highlight: the list's
    selection, on the active strip only)."""
    group = getattr(strip, "angie", None)
    regs = group.regions if group is not None else []
    hidden = {k for k, r in enumerate(regs) if r.hidden}
    sel = group.active_index if group is not None and is_active and len(regs) else None
    return hidden, sel


# --------------------------------------------------------------------------- drawing
def _visible_generated(scene, frame: int):
    ed = scene.sequence_editor
    if ed is None:
        return []
    out = []
    for s in compat.all_strips(ed):
        if s.get(TAG_ROLE) == "frames" and not s.mute and frame_index(s, frame) is not None:
            out.append(s)
    return out


def draw_callback():
    """The draw handler: never raises, never draws in background mode."""
    if bpy.app.background:
        return
    try:
        _draw(bpy.context)
    except Exception as e:  # noqa: BLE001 - a draw callback must never raise
        key = type(e).__name__ + str(e)
        if key not in _warned:
            _warned.add(key)
            print(f"ANGIE: live overlay not drawn: {type(e).__name__}: {e}")


def _draw(context):
    global _shader
    scene = compat.sequencer_scene(context)
    settings = getattr(scene, "angie", None) if scene else None
    if settings is None or not settings.live_overlay:
        return
    space = context.space_data
    if space is not None and getattr(space, "view_type", "PREVIEW") == "SEQUENCER":
        return
    frame = scene.frame_current
    strips = _visible_generated(scene, frame)
    if not strips:
        return
    import gpu
    from gpu_extras.batch import batch_for_shader
    if _shader is None:
        _shader = gpu.shader.from_builtin("POLYLINE_UNIFORM_COLOR")
    region = context.region
    width = settings.overlay_width
    gpu.state.blend_set("ALPHA")
    try:
        active_strip = compat.active_strip(context)
        for strip in strips:
            lines = strip_regions(strip, frame)
            cols = palette(max([k for k, _ in lines], default=0) + 1)
            hidden, selected = region_state(strip, strip == active_strip)
            for i, pts in lines:
                if i in hidden:
                    continue
                if settings.overlay_color_mode == "SINGLE":
                    col = tuple(settings.overlay_color)
                else:
                    col = cols[i]
                col = (col[0], col[1], col[2], col[3] * settings.overlay_opacity)
                if i == selected:      # the selected region stands out
                    col = (1.0, 1.0, 1.0, 1.0)
                _shader.bind()
                _shader.uniform_float("lineWidth", width * (2.5 if i == selected else 1.0))
                seg = []
                for j in range(len(pts)):
                    x0, y0 = pts[j]
                    x1, y1 = pts[(j + 1) % len(pts)]
                    seg += [(x0, y0, 0.0), (x1, y1, 0.0)]
                batch = batch_for_shader(_shader, "LINES", {"pos": seg})
                _shader.uniform_float("viewportSize", (region.width, region.height))
                _shader.uniform_float("color", col)
                batch.draw(_shader)
    finally:
        gpu.state.blend_set("NONE")


def register():
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceSequenceEditor.draw_handler_add(draw_callback, (), "PREVIEW",
                                                                 "POST_VIEW")


def unregister():
    global _handle, _shader
    if _handle is not None:
        try:
            bpy.types.SpaceSequenceEditor.draw_handler_remove(_handle, "PREVIEW")
        except ValueError:
            pass
        _handle = None
    _shader = None
    clear_cache()
