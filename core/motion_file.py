"""Motion files and a region's readable form.  Standard library only: Blender imports it.

A motion file is a regions.json (core/regions_file.py) whose frames may also carry "z",
the frame's exact network values (float32 mu (K, 2) in grid coordinates, then Lp
(K, 3)), base64: the rounded pixels alone cannot give back the bits the job rendered
from.  The readable form of a region (what an animator keys in Blender) is PROPS.
"""
from __future__ import annotations

import base64
import math
import struct

from .errors import AngieInputError

#: x, y: the centre in the frame's pixels (origin top-left, y down); sx, sy: standard
#: deviations along the ellipse's axes in pixels; rot: the sx axis's angle from +x in
#: degrees (clockwise on screen, as y points down)
PROPS = ("x", "y", "sx", "sy", "rot")
#: regions.positive_L's floor: the renderer adds it to l1 and l3 again, so a factor read
#: back from pixels is stored without it
L_EPS = 1e-5
#: two readable values closer than this are the same (Blender keys are float32)
TOLERANCE = 1e-3


def encode_exact(values) -> str:
    """K * 5 floats (mu then Lp, grid) -> base64 of little-endian float32."""
    return base64.b64encode(struct.pack(f"<{len(values)}f", *values)).decode("ascii")


def decode_exact(text, k: int):
    """The K * 5 floats of a frame's "z", or None when it has none or a damaged one."""
    if not isinstance(text, str):
        return None
    try:
        raw = base64.b64decode(text, validate=True)
    except ValueError:
        return None
    if len(raw) != 20 * k:
        return None
    return list(struct.unpack(f"<{5 * k}f", raw))


# --- pixels <-> the networks' grid (docs/ARCHITECTURE.md, "Conventions") -------------
def px_to_grid(mu, cov, width: int, height: int):
    """One region's pixel mean (x, y) and covariance ((cxx, cxy), (cxy, cyy)) -> grid
    mu (2) and Lp (3); None when the covariance is not positive definite."""
    sx, sy = width / 2.0, height / 2.0
    gx, gy = mu[0] / sx - 1.0, mu[1] / sy - 1.0
    cxx, cxy, cyy = cov[0][0] / (sx * sx), cov[0][1] / (sx * sy), cov[1][1] / (sy * sy)
    # regions.json rounds to 1e-4 px^2 and Blender keys are float32: a flat ellipse may
    # read back a hair from singular; within that it is floored as regions.cov_to_L does
    cpx = (cov[0][0], cov[0][1], cov[1][1])
    if cpx[0] < 0 or cpx[2] < 0 or cpx[0] * cpx[2] - cpx[1] ** 2 < -1e-3 * (cpx[0] + cpx[2] + 1e-4):
        return None
    l1 = math.sqrt(max(cxx, 1e-10))
    l2 = cxy / l1
    d = max(cyy - l2 * l2, 1e-10)
    return (gx, gy), (l1, l2, math.sqrt(d))


# --- covariance <-> readable scale and rotation ------------------------------------
def cov_to_props(cov, prev_rot: float | None = None):
    """((cxx, cxy), (cxy, cyy)) -> (sx, sy, rot degrees).  The same ellipse has four
    such forms (rot + 180, or sx and sy swapped with rot + 90); the one with rot nearest
    prev_rot is taken, so a keyed curve does not jump."""
    cxx, cxy, cyy = float(cov[0][0]), float(cov[0][1]), float(cov[1][1])
    half = 0.5 * (cxx - cyy)
    r = math.hypot(half, cxy)
    m = 0.5 * (cxx + cyy)
    a, b = math.sqrt(max(m + r, 0.0)), math.sqrt(max(m - r, 0.0))
    rot = math.degrees(0.5 * math.atan2(2.0 * cxy, cxx - cyy))
    if prev_rot is None:
        return a, b, rot
    best = None
    for sa, sb, base in ((a, b, rot), (b, a, rot + 90.0)):
        k = round((prev_rot - base) / 180.0)
        cand = (sa, sb, base + 180.0 * k)
        if best is None or abs(cand[2] - prev_rot) < abs(best[2] - prev_rot):
            best = cand
    return best


def props_to_cov(sx: float, sy: float, rot: float):
    c, s = math.cos(math.radians(rot)), math.sin(math.radians(rot))
    a, b = sx * sx, sy * sy
    cxy = (a - b) * c * s
    return [[a * c * c + b * s * s, cxy], [cxy, a * s * s + b * c * c]]


def frames_to_props(frames) -> list:
    """regions.json frames -> per frame, per region (x, y, sx, sy, rot), with each
    region's rotation continued from the frame before."""
    out, prev = [], None
    for fr in frames:
        row = []
        for k, (mu, cov) in enumerate(zip(fr["mu"], fr["cov"])):
            sx, sy, rot = cov_to_props(cov, None if prev is None else prev[k][4])
            row.append((float(mu[0]), float(mu[1]), sx, sy, rot))
        out.append(row)
        prev = row
    return out


def props_to_frame(row) -> dict:
    """Per region (x, y, sx, sy, rot) -> a regions.json frame {"mu", "cov"}."""
    return {"mu": [[float(p[0]), float(p[1])] for p in row],
            "cov": [props_to_cov(p[2], p[3], p[4]) for p in row]}


def same_props(a, b, tol: float = TOLERANCE) -> bool:
    return all(abs(x - y) <= tol * max(1.0, abs(y)) for pa, pb in zip(a, b) for x, y in zip(pa, pb))


def same_frame(a: dict, b: dict, tol: float = TOLERANCE) -> bool:
    """Two regions.json frames show the same motion (within Blender's float32 keys)."""
    def flat(fr):
        return [float(v) for m in fr["mu"] for v in m] + \
            [float(v) for c in fr["cov"] for row in c for v in row]
    fa, fb = flat(a), flat(b)
    return len(fa) == len(fb) and all(abs(x - y) <= tol * max(1.0, abs(y)) for x, y in zip(fa, fb))


# --- a motion file's frames, checked -------------------------------------------------
def frame_values(path, data: dict, num_regions: int) -> list:
    """Every frame's K * 5 grid values (mu, Lp): "z" where it is present and whole,
    else from the pixels.  A value that is not a number, a centre outside the frame or
    a shape that is no ellipse is refused with one line naming the frame."""
    W, H, K = data["width"], data["height"], data["num_regions"]
    if K != num_regions:
        raise AngieInputError(f"motion file '{path}' has {K} regions but the model has {num_regions}; "
                              "make the motion with this model (python -m core motion)")
    frames = data["frames"]
    if len(frames) != data["n_frames"] or not frames:
        raise AngieInputError(f"motion file '{path}' holds {len(frames)} frames but says "
                              f"{data['n_frames']}; write it again")
    out = []
    for i, fr in enumerate(frames):
        where = f"motion file '{path}' frame {i + 1}"
        try:
            mus, covs = fr["mu"], fr["cov"]
            if len(mus) != K or len(covs) != K:
                raise ValueError
            pairs = [((float(m[0]), float(m[1])),
                      ((float(c[0][0]), float(c[0][1])), (float(c[1][0]), float(c[1][1]))))
                     for m, c in zip(mus, covs)]
        except (KeyError, TypeError, ValueError, IndexError):
            raise AngieInputError(f"{where} is not K = {K} regions of mu [x, y] and cov "
                                  "[[cxx, cxy], [cxy, cyy]]; write it again") from None
        for k, (m, c) in enumerate(pairs):
            if not all(math.isfinite(v) for v in (*m, *c[0], *c[1])):
                raise AngieInputError(f"{where} region {k} has a value that is not a number; "
                                      "fix the keys of that frame (or Reset motion)")
            # the predicted motion itself may step past the border (drift); a whole frame
            # beyond it is an edit gone wrong
            if not (-W <= m[0] <= 2 * W and -H <= m[1] <= 2 * H):
                raise AngieInputError(f"{where} region {k} centre ({m[0]:.1f}, {m[1]:.1f}) is outside "
                                      f"the {W} x {H} frame; move it back inside")
        exact = decode_exact(fr.get("z"), K)
        if exact is not None and all(math.isfinite(v) for v in exact):
            out.append(exact)
            continue
        vals_mu, vals_L = [], []
        for k, (m, c) in enumerate(pairs):
            g = px_to_grid(m, c, W, H)
            if g is None or abs(c[0][1] - c[1][0]) > 1e-6 * max(1.0, abs(c[0][1])) or \
                    max(c[0][0], c[1][1]) > 100.0 * max(W, H) ** 2:   # sigma 10 frames
                raise AngieInputError(f"{where} region {k} shape is no ellipse inside the frame "
                                      "(scale zero, negative or far too large); fix its scale keys")
            vals_mu += g[0]
            vals_L += (max(g[1][0] - L_EPS, 0.0), g[1][1], max(g[1][2] - L_EPS, 0.0))
        out.append(vals_mu + vals_L)
    return out
