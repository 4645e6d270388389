"""Region ellipses as an RGBA overlay (numpy only, no torch).

Details: docs/ARCHITECTURE.md, "core/overlay.py".
"""
from __future__ import annotations

import colorsys

import numpy as np

# 3 x 5 bitmap digits, rows top to bottom, 3 bits per row (MSB = left column)
_DIGITS = {
    "0": (0b111, 0b101, 0b101, 0b101, 0b111),
    "1": (0b010, 0b110, 0b010, 0b010, 0b111),
    "2": (0b111, 0b001, 0b111, 0b100, 0b111),
    "3": (0b111, 0b001, 0b111, 0b001, 0b111),
    "4": (0b101, 0b101, 0b111, 0b001, 0b001),
    "5": (0b111, 0b100, 0b111, 0b001, 0b111),
    "6": (0b111, 0b100, 0b111, 0b101, 0b111),
    "7": (0b111, 0b001, 0b010, 0b010, 0b010),
    "8": (0b111, 0b101, 0b111, 0b101, 0b111),
    "9": (0b111, 0b101, 0b111, 0b001, 0b111),
}
_GLYPHS = {k: np.array([[(row >> (2 - c)) & 1 for c in range(3)] for row in v], np.float32)
           for k, v in _DIGITS.items()}


def palette(k: int, alpha: float = 1.0) -> list[tuple]:
    """K distinct colours (r, g, b, a): evenly spaced hues on the HSV wheel, saturation
    0.9, value 1 (the add-on's swatches are these too)."""
    k = int(k)
    return [colorsys.hsv_to_rgb(i / max(k, 1), 0.9, 1.0) + (float(alpha),) for i in range(k)]


def default_palette(k: int) -> np.ndarray:
    """palette(k) as a (K, 4) float32 array."""
    return np.asarray(palette(k), np.float32).reshape(int(k), 4)


_MASKS: dict = {}


def text_mask(text: str, scale: int = 1) -> np.ndarray:
    """Coverage mask (5*scale, (4*len-1)*scale) of a string of digits (others skipped)."""
    key = (str(text), max(1, int(scale)))
    hit = _MASKS.get(key)
    if hit is not None:
        return hit
    glyphs = [_GLYPHS[ch] for ch in str(text) if ch in _GLYPHS]
    if not glyphs:
        return np.zeros((0, 0), np.float32)
    gap = np.zeros((5, 1), np.float32)
    parts = []
    for i, g in enumerate(glyphs):
        if i:
            parts.append(gap)
        parts.append(g)
    m = np.concatenate(parts, axis=1)
    s = key[1]
    m = np.kron(m, np.ones((s, s), np.float32))
    m.setflags(write=False)
    if len(_MASKS) < 4096:
        _MASKS[key] = m
    return m


def _colors(colors, k: int) -> np.ndarray:
    if colors is None:
        return default_palette(k)
    c = np.asarray(colors, np.float32)
    if c.ndim == 1:
        c = np.broadcast_to(c, (k, c.shape[0]))
    if c.ndim != 2 or c.shape[0] != k or c.shape[1] not in (3, 4):
        raise ValueError(f"colors must be (K, 3) or (K, 4) with K = {k}, got {c.shape}")
    if c.shape[1] == 3:
        c = np.concatenate([c, np.ones((k, 1), np.float32)], axis=1)
    return np.clip(c, 0.0, 1.0)


def _over(acc: np.ndarray, cov: np.ndarray, rgba: np.ndarray, ys: slice, xs: slice) -> None:
    """Composite one flat-coloured layer with coverage `cov` over the planar
    premultiplied accumulator acc (4, H, W) inside the box:
    P = c a + P (1 - a), A = a + A (1 - a)."""
    a = cov * np.float32(rgba[3])
    box = acc[:, ys, xs]
    box *= (np.float32(1.0) - a)[None]
    premult = np.array([rgba[0], rgba[1], rgba[2], 1.0], np.float32)[:, None, None]
    box += premult * a[None]


def draw_regions(mu_px, cov_px, width: int, height: int, colors=None,
                 line_width: float = 2.0, labels: bool = False, n_sigma: float = 1.0,
                 dot_radius: float | None = None) -> np.ndarray:
    """Regions -> RGBA float32 (height, width, 4), straight alpha in [0, 1].

    mu_px (K, 2) centres (x, y) in pixels; cov_px (K, 2, 2) covariances in pixels^2;
    colors (K, 4) or (K, 3) floats in [0, 1] (None: `default_palette(K)`); line_width
    in pixels; labels: draw each region's index next to its centre; n_sigma: the
    ellipse drawn is the n_sigma contour; dot_radius: centre dot radius in pixels
    (default max(1.5, line_width)).  Regions partly or wholly off the image, or with
    non-finite / degenerate covariances, are clipped or skipped, never an error."""
    w, h = int(width), int(height)
    if w < 1 or h < 1:
        raise ValueError(f"image size must be positive, got {w} x {h}")
    mu = np.asarray(mu_px, np.float64).reshape(-1, 2)
    cov = np.asarray(cov_px, np.float64).reshape(-1, 2, 2)
    k = mu.shape[0]
    if cov.shape[0] != k:
        raise ValueError(f"mu has {k} regions but cov has {cov.shape[0]}")
    cols = _colors(colors, k)
    lw = max(float(line_width), 0.0)
    half = lw / 2.0
    ns = max(float(n_sigma), 1e-6)
    dot_r = max(1.5, lw) if dot_radius is None else max(float(dot_radius), 0.0)
    lscale = max(1, int(round(lw))) if labels else 1

    acc = np.zeros((4, h, w), np.float32)      # planar, premultiplied
    used: list[tuple[int, int, int, int]] = []

    for i in range(k):
        m = mu[i]
        c = 0.5 * (cov[i] + cov[i].T)
        if not (np.all(np.isfinite(m)) and np.all(np.isfinite(c))):
            continue
        # regularise: a degenerate (flat) covariance draws as a thin ellipse, not a crash
        c = c + np.eye(2) * max(1e-6, 1e-9 * float(np.trace(np.abs(c))))
        det = c[0, 0] * c[1, 1] - c[0, 1] * c[1, 0]
        if not det > 0 or c[0, 0] <= 0 or c[1, 1] <= 0:
            continue
        a_mat = np.array([[c[1, 1], -c[0, 1]], [-c[1, 0], c[0, 0]]]) / det / (ns * ns)
        ex = ns * np.sqrt(c[0, 0]) + half + 2.0
        ey = ns * np.sqrt(c[1, 1]) + half + 2.0
        ex = max(ex, dot_r + 2.0)
        ey = max(ey, dot_r + 2.0)
        x0, x1 = int(np.floor(m[0] - ex)), int(np.ceil(m[0] + ex)) + 1
        y0, y1 = int(np.floor(m[1] - ey)), int(np.ceil(m[1] + ey)) + 1
        x0, x1 = max(x0, 0), min(x1, w)
        y0, y1 = max(y0, 0), min(y1, h)
        if x0 < x1 and y0 < y1:
            cover = _outline(x0, x1, y0, y1, m, a_mat, half)
            if dot_r > 0:
                _dot(cover, x0, y0, m, dot_r)
            _over(acc, cover, cols[i], slice(y0, y1), slice(x0, x1))
            used.append((x0, x1, y0, y1))
        if labels:
            mask = text_mask(str(i), lscale)
            if mask.size:
                # to the upper right of the centre dot
                tx = int(np.floor(m[0] + dot_r + 2))
                ty = int(np.floor(m[1] - dot_r - 2)) - mask.shape[0]
                box = _blit(acc, mask, tx, ty, cols[i])
                if box is not None:
                    used.append(box)

    if used:  # un-premultiply only inside the union of the drawn boxes
        ux0, uy0 = min(b[0] for b in used), min(b[2] for b in used)
        ux1, uy1 = max(b[1] for b in used), max(b[3] for b in used)
        sub = acc[:, uy0:uy1, ux0:ux1]
        sub[:3] /= np.maximum(sub[3], np.float32(1e-12))[None]
        np.clip(sub, 0.0, 1.0, out=sub)
    return np.ascontiguousarray(acc.transpose(1, 2, 0))


def _outline(x0: int, x1: int, y0: int, y1: int, m, a_mat, half: float) -> np.ndarray:
    """Coverage of the ellipse q(x) = 1 outline over the box [y0:y1, x0:x1]."""
    f32 = np.float32
    dx = (np.arange(x0, x1, dtype=f32) + f32(0.5 - m[0]))[None, :]
    dy = (np.arange(y0, y1, dtype=f32) + f32(0.5 - m[1]))[:, None]
    a00, a01, a11 = f32(a_mat[0, 0]), f32(0.5 * (a_mat[0, 1] + a_mat[1, 0])), f32(a_mat[1, 1])
    gx = a00 * dx + a01 * dy            # (A d)_x over the box
    gy = a01 * dx + a11 * dy
    q = dx * gx
    q += dy * gy
    gx *= gx
    gy *= gy
    gx += gy
    np.sqrt(gx, out=gx)
    gx *= f32(2.0)                      # |grad q| = 2 |A d|
    np.maximum(gx, f32(1e-12), out=gx)
    q -= f32(1.0)
    np.abs(q, out=q)
    q /= gx                             # distance estimate |q - 1| / |grad q|
    np.subtract(f32(half + 0.5), q, out=q)
    np.minimum(q, f32(1.0), out=q)
    np.maximum(q, f32(0.0), out=q)
    return q


def _dot(cover: np.ndarray, x0: int, y0: int, m, r: float) -> None:
    """max() a filled anti-aliased disc of radius r at m into cover (box origin x0, y0)."""
    bh, bw = cover.shape
    cx0 = max(int(np.floor(m[0] - r - 1)) - x0, 0)
    cx1 = min(int(np.ceil(m[0] + r + 1)) + 1 - x0, bw)
    cy0 = max(int(np.floor(m[1] - r - 1)) - y0, 0)
    cy1 = min(int(np.ceil(m[1] + r + 1)) + 1 - y0, bh)
    if cx0 >= cx1 or cy0 >= cy1:
        return
    f32 = np.float32
    dx = (np.arange(x0 + cx0, x0 + cx1, dtype=f32) + f32(0.5 - m[0]))[None, :]
    dy = (np.arange(y0 + cy0, y0 + cy1, dtype=f32) + f32(0.5 - m[1]))[:, None]
    d = np.sqrt(dx * dx + dy * dy)
    np.subtract(f32(r + 0.5), d, out=d)
    np.clip(d, 0.0, 1.0, out=d)
    sub = cover[cy0:cy1, cx0:cx1]
    np.maximum(sub, d, out=sub)


def _blit(acc, mask: np.ndarray, tx: int, ty: int, rgba: np.ndarray):
    h, w = acc.shape[1:]
    mh, mw = mask.shape
    x0, y0 = max(tx, 0), max(ty, 0)
    x1, y1 = min(tx + mw, w), min(ty + mh, h)
    if x0 >= x1 or y0 >= y1:
        return None
    sub = mask[y0 - ty:y1 - ty, x0 - tx:x1 - tx]
    _over(acc, sub, rgba, slice(y0, y1), slice(x0, x1))
    return x0, x1, y0, y1


def to_uint8(rgba: np.ndarray) -> np.ndarray:
    """float RGBA in [0, 1] -> uint8 (for previews and the Blender image API)."""
    return np.rint(np.clip(rgba, 0.0, 1.0) * 255.0).astype(np.uint8)
