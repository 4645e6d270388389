"""Version 3 of the synthetic speaker's picture: the looks and their renderer.

core/lab/synth.py makes the audio and the joint angles; this module draws them.
Details: docs/ARCHITECTURE.md, "core/lab/synth.py".
"""
from __future__ import annotations

import copy
import math

import numpy as np

from ..errors import AngieInputError

#: the 2D joints written per frame to meta.json ("joints_2d"), in pixels
POINTS = ("head_top", "nose", "neck", "r_shoulder", "l_shoulder", "r_elbow", "l_elbow",
          "r_wrist", "l_wrist", "r_hand_tip", "l_hand_tip", "r_hip", "l_hip")
#: the part label map of Renderer.draw(..., parts=True): index = label value
PARTS = ("background", "hair", "torso", "neck", "head", "r_upper_arm", "r_forearm", "r_hand",
         "l_upper_arm", "l_forearm", "l_hand")
_P = {n: i for i, n in enumerate(PARTS)}

# Proportions in image half-widths (the frame spans -1..1 before the framing's scale).
BODY = {"x": 0.0, "shoulder_y": -0.12, "head_r": 0.175, "head_aspect": 1.2, "neck_len": 0.10,
        "neck_r": 0.062, "shoulder_w": 0.37, "torso_w": 0.42, "torso_flare": 0.08,
        "torso_len": 0.95, "hip_w": 0.24, "upper_arm": 0.41, "forearm": 0.35, "arm_r": 0.066,
        "fore_r": 0.052, "palm_len": 0.115, "palm_w": 0.058, "finger_len": 0.098,
        "finger_r": 0.0165}
# builds: factors on BODY (w: shoulders, torso, hips, arm radii; head; arm: lengths)
BUILDS = {"average": {}, "broad": {"w": 1.10, "head": 0.96}, "slim": {"w": 0.90, "arm": 1.04},
          "small_head": {"head": 0.90, "neck": 1.15}, "large_head": {"head": 1.08, "neck": 0.85},
          "long_arms": {"arm": 1.07, "w": 0.96}, "stocky": {"w": 1.14, "arm": 0.94, "neck": 0.8}}


def _look(name, skin, hair, hair_style, shirt, pattern, pattern_color, sleeves, neckline,
          trousers, bg, bg_colors, build, framing):
    return {"name": name, "skin": skin, "hair": hair, "hair_style": hair_style, "shirt": shirt,
            "pattern": pattern, "pattern_color": pattern_color, "long_sleeves": sleeves,
            "neckline": neckline, "trousers": trousers, "bg": bg, "bg_colors": bg_colors,
            "build": build, "framing": framing}


# Looks: skin, hair (colour, style), clothes (colour, pattern, sleeves, neckline),
# background (flat .. busy) and framing (scale, dx, dy; each clip jitters around it).
LOOKS = [
    _look("amber_blue_stripes", [0.90, 0.72, 0.58], [0.20, 0.12, 0.07], "short",
          [0.16, 0.33, 0.64], "stripes_v", [0.10, 0.22, 0.46], False, 0.9, [0.20, 0.20, 0.24],
          "stripes", [[0.82, 0.80, 0.70], [0.60, 0.66, 0.62]], "average", [1.0, 0.0, 0.0]),
    _look("umber_red", [0.56, 0.38, 0.27], [0.08, 0.06, 0.06], "long",
          [0.72, 0.20, 0.18], "plain", [0.55, 0.13, 0.12], True, 1.0, [0.15, 0.15, 0.18],
          "blobs", [[0.35, 0.50, 0.58], [0.80, 0.74, 0.52]], "slim", [1.05, 0.03, 0.02]),
    _look("tan_mustard_checks", [0.78, 0.60, 0.44], [0.45, 0.28, 0.12], "curly",
          [0.85, 0.70, 0.22], "checks", [0.62, 0.45, 0.12], False, 0.8, [0.30, 0.24, 0.18],
          "tiles", [[0.50, 0.42, 0.55], [0.72, 0.70, 0.78]], "broad", [0.95, -0.04, 0.03]),
    _look("rose_purple_bands", [0.95, 0.80, 0.70], [0.80, 0.66, 0.40], "bun",
          [0.38, 0.24, 0.52], "stripes_h", [0.26, 0.15, 0.38], True, 1.1, [0.22, 0.22, 0.26],
          "gradient", [[0.62, 0.74, 0.60], [0.36, 0.46, 0.38]], "small_head", [1.0, 0.02, -0.02]),
    _look("deep_grey", [0.36, 0.24, 0.18], [0.06, 0.05, 0.05], "short",
          [0.55, 0.56, 0.58], "plain", [0.45, 0.46, 0.48], False, 0.85, [0.12, 0.12, 0.14],
          "flat", [[0.74, 0.70, 0.64], [0.74, 0.70, 0.64]], "stocky", [0.92, 0.0, 0.04]),
    _look("olive_navy_dots", [0.70, 0.54, 0.40], [0.16, 0.10, 0.06], "long",
          [0.12, 0.16, 0.30], "dots", [0.78, 0.78, 0.72], True, 0.95, [0.30, 0.28, 0.25],
          "busy", [[0.55, 0.48, 0.40], [0.30, 0.36, 0.45]], "average", [1.08, -0.03, 0.0]),
    _look("pale_green_stripes", [0.97, 0.86, 0.78], [0.50, 0.36, 0.22], "short",
          [0.24, 0.50, 0.30], "stripes_v", [0.86, 0.88, 0.80], False, 1.0, [0.40, 0.34, 0.26],
          "room", [[0.80, 0.76, 0.66], [0.50, 0.40, 0.32]], "long_arms", [1.0, 0.05, 0.0]),
    _look("brown_white_bands", [0.48, 0.32, 0.22], [0.07, 0.05, 0.04], "bald",
          [0.88, 0.88, 0.85], "stripes_h", [0.16, 0.22, 0.42], False, 0.9, [0.18, 0.18, 0.22],
          "tiles", [[0.42, 0.30, 0.26], [0.60, 0.50, 0.40]], "broad", [0.97, -0.02, -0.02]),
    _look("beige_black", [0.86, 0.68, 0.54], [0.10, 0.08, 0.07], "bun",
          [0.12, 0.12, 0.13], "plain", [0.20, 0.20, 0.22], True, 1.05, [0.25, 0.22, 0.30],
          "busy", [[0.76, 0.72, 0.62], [0.52, 0.30, 0.26]], "slim", [1.04, 0.0, 0.03]),
    _look("honey_pink_checks", [0.74, 0.52, 0.36], [0.30, 0.18, 0.10], "curly",
          [0.85, 0.50, 0.58], "checks", [0.95, 0.88, 0.88], False, 0.9, [0.20, 0.24, 0.34],
          "stripes", [[0.40, 0.44, 0.60], [0.58, 0.62, 0.74]], "large_head", [0.94, 0.04, 0.0]),
    _look("ebony_yellow", [0.30, 0.20, 0.15], [0.05, 0.04, 0.04], "curly",
          [0.92, 0.80, 0.30], "plain", [0.80, 0.66, 0.20], False, 0.95, [0.16, 0.16, 0.16],
          "blobs", [[0.30, 0.34, 0.40], [0.64, 0.56, 0.46]], "average", [1.02, -0.05, 0.01]),
    _look("ivory_brown_dots", [0.92, 0.76, 0.64], [0.62, 0.62, 0.62], "short",
          [0.46, 0.32, 0.22], "dots", [0.80, 0.68, 0.50], True, 0.9, [0.30, 0.30, 0.34],
          "room", [[0.66, 0.72, 0.78], [0.40, 0.34, 0.30]], "stocky", [0.98, 0.02, 0.03]),
    # held out: never used in training (the stand-in for a new person's photo); shirt,
    # hair and background colours that no training look has
    _look("unseen_teal_bands", [0.64, 0.46, 0.33], [0.14, 0.10, 0.08], "short",
          [0.10, 0.52, 0.55], "stripes_h", [0.90, 0.90, 0.85], False, 0.95, [0.22, 0.20, 0.18],
          "busy", [[0.85, 0.62, 0.45], [0.35, 0.30, 0.42]], "average", [1.0, -0.02, 0.01]),
    _look("unseen_orange", [0.42, 0.28, 0.20], [0.06, 0.05, 0.05], "long",
          [0.90, 0.45, 0.12], "plain", [0.70, 0.32, 0.08], True, 1.0, [0.14, 0.18, 0.28],
          "gradient", [[0.55, 0.70, 0.86], [0.30, 0.40, 0.58]], "broad", [1.03, 0.03, 0.0]),
    _look("unseen_lilac_checks", [0.88, 0.70, 0.60], [0.55, 0.18, 0.08], "curly",
          [0.70, 0.62, 0.85], "checks", [0.50, 0.42, 0.66], False, 0.85, [0.26, 0.26, 0.30],
          "tiles", [[0.86, 0.84, 0.60], [0.66, 0.60, 0.40]], "slim", [0.96, 0.0, 0.02]),
    _look("unseen_olive_dots", [0.82, 0.64, 0.50], [0.86, 0.76, 0.50], "short",
          [0.45, 0.48, 0.20], "dots", [0.20, 0.20, 0.10], True, 0.9, [0.34, 0.26, 0.20],
          "room", [[0.88, 0.80, 0.84], [0.44, 0.50, 0.52]], "long_arms", [1.0, -0.04, 0.0]),
]
_BY_NAME = {lk["name"]: i for i, lk in enumerate(LOOKS)}
#: the documented split: looks of the training footage, and looks never trained on
TRAIN_LOOKS = tuple(lk["name"] for lk in LOOKS if not lk["name"].startswith("unseen_"))
UNSEEN_LOOKS = tuple(lk["name"] for lk in LOOKS if lk["name"].startswith("unseen_"))
LOOK_SETS = {"train": TRAIN_LOOKS, "unseen": UNSEEN_LOOKS, "all": TRAIN_LOOKS + UNSEEN_LOOKS}


def get_look(look) -> dict:
    """A look dict from a name of LOOKS, an index into it, or a dict (returned as is)."""
    if isinstance(look, dict):
        return look
    if isinstance(look, (int, np.integer)):
        if not 0 <= int(look) < len(LOOKS):
            raise AngieInputError(f"look index {look} is outside 0..{len(LOOKS) - 1}")
        return copy.deepcopy(LOOKS[int(look)])
    if look not in _BY_NAME:
        raise AngieInputError(f"unknown look '{look}'; the looks are {', '.join(_BY_NAME)}")
    return copy.deepcopy(LOOKS[_BY_NAME[look]])


def body_of(look: dict) -> dict:
    b = dict(BODY)
    f = BUILDS[look["build"]]
    for k in ("shoulder_w", "torso_w", "hip_w", "arm_r", "fore_r", "palm_w"):
        b[k] *= f.get("w", 1.0)
    for k in ("head_r",):
        b[k] *= f.get("head", 1.0)
    for k in ("upper_arm", "forearm"):
        b[k] *= f.get("arm", 1.0)
    b["neck_len"] *= f.get("neck", 1.0)
    return b


def clip_framing(look: dict, rng: np.random.Generator) -> dict:
    """The look's framing jittered per clip: scale x U(0.93, 1.07), offsets +-0.05, +-0.04
    (image half-widths)."""
    s, dx, dy = look["framing"]
    return {"scale": round(float(s * rng.uniform(0.93, 1.07)), 5),
            "dx": round(float(dx + rng.uniform(-0.05, 0.05)), 5),
            "dy": round(float(dy + rng.uniform(-0.04, 0.04)), 5)}


# --------------------------------------------------------------------------- background

def background(look: dict, size: int) -> np.ndarray:
    """Static background (H, W, 3) float32, a function of the look and the size only."""
    seed = sum(ord(c) * (i + 1) for i, c in enumerate(look["name"]))
    rng = np.random.default_rng(np.random.SeedSequence([4301, seed]))
    px = 2.0 / size
    xs = ((2 * np.arange(size) + 1) / size - 1).astype(np.float64)
    X, Y = np.meshgrid(xs, xs)
    c1 = np.asarray(look["bg_colors"][0], np.float64)
    c2 = np.asarray(look["bg_colors"][1], np.float64)
    kind = look["bg"]

    def smooth(v, width):        # 0..1 step of v across `width` (at least a pixel): no aliasing
        return np.clip(0.5 + v / max(width, px), 0.0, 1.0)

    if kind == "flat":
        m = np.zeros_like(X)
    elif kind == "gradient":
        m = np.clip(0.5 + 0.6 * (Y * 0.8 + X * 0.3), 0, 1)
    elif kind == "stripes":
        ang = rng.uniform(0.3, 1.2)
        v = np.sin(2 * np.pi * (X * np.cos(ang) + Y * np.sin(ang)) / rng.uniform(0.35, 0.55))
        m = 0.5 + 0.5 * np.tanh(2.0 * v)
    elif kind == "tiles":
        f = np.pi / rng.uniform(0.25, 0.4)
        m = smooth(np.sin(f * X + 0.3) * np.sin(f * Y + 0.7), 0.15)
    elif kind == "blobs":
        m = np.zeros_like(X)
        for _ in range(6):
            kx, ky = rng.normal(0, 3.0, 2)
            m += np.sin(kx * X + ky * Y + rng.uniform(0, 2 * np.pi))
        m = 0.5 + 0.5 * np.tanh(0.8 * m)
    elif kind == "room":      # a wall, a floor line, a window and a picture frame
        m = smooth(Y - 0.55, 0.01)
        img = c1 * (1 - m[..., None]) + c2 * m[..., None]
        for (x0, x1, y0, y1), col in (((rng.uniform(-0.95, -0.6), None, -0.8, -0.1), [0.86, 0.92, 0.98]),
                                      ((rng.uniform(0.45, 0.6), None, -0.7, -0.25), list(c2 * 0.7))):
            x1 = x0 + 0.35
            inside = (smooth(X - x0, px) * smooth(x1 - X, px) * smooth(Y - y0, px) * smooth(y1 - Y, px))
            frame = (smooth(X - x0 + 0.03, px) * smooth(x1 + 0.03 - X, px) * smooth(Y - y0 + 0.03, px)
                     * smooth(y1 + 0.03 - Y, px))
            img = img * (1 - frame[..., None]) + np.asarray([0.3, 0.25, 0.2]) * frame[..., None]
            img = img * (1 - inside[..., None]) + np.asarray(col) * inside[..., None]
        m = None
    else:  # busy: shelves of books of random colours and sizes over a textured wall
        noise = np.zeros_like(X)
        for octave in range(4):
            k = 2.0 ** octave * 2.5
            for _ in range(3):
                kx, ky = rng.normal(0, k, 2)
                noise += np.sin(kx * X + ky * Y + rng.uniform(0, 2 * np.pi)) / (octave + 1)
        img = c1 * (1 - 0.15 * np.tanh(noise)[..., None])
        for y_shelf in np.arange(-0.9, 1.0, 0.45):
            img *= 1 - 0.5 * (smooth(Y - y_shelf, px) * smooth(y_shelf + 0.04 - Y, px))[..., None]
            x = -1.0
            while x < 1.0:
                w = rng.uniform(0.035, 0.09)
                h = rng.uniform(0.22, 0.38)
                col = np.clip(c2 + rng.uniform(-0.3, 0.3, 3), 0.05, 0.95)
                book = (smooth(X - x, px) * smooth(x + w - X, px) * smooth(Y - (y_shelf - h), px)
                        * smooth(y_shelf - Y, px))
                img = img * (1 - book[..., None]) + col * book[..., None]
                x += w + rng.uniform(0.0, 0.03)
        m = None
    if m is not None:
        img = c1 * (1 - m[..., None]) + c2 * m[..., None]
    img = img * (1.0 - 0.12 * (X ** 2 + 0.5 * (Y + 0.2) ** 2))[..., None]   # soft vignette
    grain = np.random.default_rng(np.random.SeedSequence([4302, seed, size])).standard_normal(
        (size, size, 1)) * 0.008
    return np.clip(img + grain, 0, 1).astype(np.float32)


# --------------------------------------------------------------------------- renderer

def _col(a):
    """(T,) -> (T, 1, 1) float32 for broadcasting over an image crop."""
    return np.asarray(a, np.float32).reshape(-1, 1, 1)


# light from the upper left, in front; shading = (AMB + DIF * n.L) / (AMB + DIF * L_z)
_L = np.array([-0.45, -0.55, 0.70]) / np.linalg.norm([-0.45, -0.55, 0.70])
_AMB, _DIF = 0.50, 0.55
_NORM = 1.0 / (_AMB + _DIF * _L[2])
# stroke kinds' finger fans (rad between neighbouring fingers when fully open)
_FAN = np.array([-0.22, -0.07, 0.08, 0.24], np.float32)
_FINGER = np.array([0.92, 1.0, 0.94, 0.76], np.float32)        # relative finger lengths
_FINGER_POS = np.array([-0.72, -0.24, 0.24, 0.70], np.float32)  # across the palm


def _lit(nx, ny):
    nz = np.sqrt(np.clip(1.0 - nx * nx - ny * ny, 0.0, 1.0))
    ndl = nx * np.float32(_L[0]) + ny * np.float32(_L[1]) + nz * np.float32(_L[2])
    return (np.float32(_AMB) + np.float32(_DIF) * np.clip(ndl, 0.0, 1.0)) * np.float32(_NORM)


class Renderer:
    """Draws one look at one size and framing.  `frames(J)` renders joint rows (T, n)
    named by `joint_names` (synth.JOINTS_V3) as (T, H, W, 3) uint8, vectorised over a
    chunk of frames and over the pixels of each shape's bounding box (the union over the
    chunk).  Shapes are signed distance fields with a one-pixel coverage ramp (box-filter
    anti-aliasing), lit as cylinders and ellipsoids, composited back to front."""

    def __init__(self, look: dict, size: int, framing: dict, joint_names):
        self.look = look
        self.size = int(size)
        self.b = body_of(look)
        self.ji = {n: i for i, n in enumerate(joint_names)}
        sc, ox, oy = float(framing["scale"]), float(framing["dx"]), float(framing["dy"])
        self.sc, self.ox, self.oy = sc, ox, oy
        xs = (2 * np.arange(self.size) + 1) / self.size - 1
        self.xs = ((xs - ox) / sc).astype(np.float32)          # pixel centres in body units
        self.ys = ((xs - oy) / sc).astype(np.float32)
        self.px = 2.0 / self.size / sc
        self.inv_px = np.float32(1.0 / self.px)
        self.bg = background(look, self.size)
        f = lambda k: np.asarray(look[k], np.float32)   # noqa: E731
        self.skin, self.hair, self.shirt = f("skin"), f("hair"), f("shirt")
        self.pattern_col, self.trousers = f("pattern_color"), f("trousers")
        self.sleeve = self.shirt * np.float32(0.94)
        self.fore = self.sleeve if look["long_sleeves"] else self.skin
        self.dark = np.array([0.10, 0.07, 0.07], np.float32)
        self.white = np.array([0.93, 0.92, 0.90], np.float32)
        self.lips = np.clip(self.skin * np.array([0.80, 0.50, 0.52], np.float32), 0, 1)
        self.mouth_in = np.array([0.22, 0.06, 0.07], np.float32)
        # frames per chunk: 8 at 128 x 128 (measured fastest there), 32 at 64, one at 512
        self.chunk = int(np.clip(round(8 * (128.0 / self.size) ** 2), 1, 32))

    # ---- geometry -----------------------------------------------------------------
    def skeleton(self, J) -> dict:
        """Points (T, 2) in body units and the angles the drawing needs."""
        b = self.b
        J = np.atleast_2d(np.asarray(J, np.float64))
        T = len(J)

        def g(n):
            return J[:, self.ji[n]] if n in self.ji else np.zeros(T)
        xc = b["x"] + 0.5 * g("torso_lean")
        sy = b["shoulder_y"] - g("breath")
        hip_y = np.full(T, b["shoulder_y"] + b["torso_len"])
        tilt = g("torso_tilt")
        ct, st = np.cos(tilt), np.sin(tilt)

        def rot(p):            # the upper body sways about the hips' centre
            dx, dy = p[:, 0] - xc, p[:, 1] - hip_y
            return np.stack([xc + ct * dx - st * dy, hip_y + st * dx + ct * dy], 1)

        hh = b["head_r"] * b["head_aspect"]
        sk = {"xc": xc, "sy": sy, "hip_y": hip_y, "tilt": tilt, "hh": hh,
              "yaw": g("head_yaw"), "roll": g("head_roll") + tilt, "nod": g("head_dy"),
              "mouth": g("mouth")}
        head_local = np.stack([xc + g("head_dx"), sy - b["neck_len"] - 0.85 * hh + g("head_dy")], 1)
        sk["head"] = rot(head_local)
        sk["neck"] = rot(np.stack([xc, sy], 1))
        sk["neck_base"] = rot(np.stack([xc, sy + 0.05], 1))
        for side, s in (("r", -1.0), ("l", 1.0)):
            th = g(side + "_shoulder")
            al = th + g(side + "_elbow")
            wa = al + g(side + "_wrist")
            sh = np.stack([xc + s * b["shoulder_w"], sy + 0.04 - g(side + "_shrug")], 1)
            el = sh + b["upper_arm"] * np.stack([s * np.sin(th), np.cos(th)], 1)
            wr = el + b["forearm"] * np.stack([s * np.sin(al), np.cos(al)], 1)
            hd = np.stack([s * np.sin(wa), np.cos(wa)], 1)
            hd = np.stack([ct * hd[:, 0] - st * hd[:, 1], st * hd[:, 0] + ct * hd[:, 1]], 1)
            sh, el, wr = rot(sh), rot(el), rot(wr)
            opn = np.clip(g(side + "_hand_open"), 0.0, 1.0)
            ext = 0.35 + 0.65 * opn               # a closing hand curls its fingers in
            tip = wr + hd * (0.92 * b["palm_len"] + b["finger_len"] * ext)[:, None]
            sk[side] = {"sh": sh, "el": el, "wr": wr, "hd": hd, "open": opn,
                        "turn": g(side + "_hand_turn"), "tip": tip, "s": s}
            sk[side + "_hip"] = rot(np.stack([xc + s * b["hip_w"], hip_y], 1))
        c, s_ = np.cos(sk["roll"]), np.sin(sk["roll"])
        up = np.stack([s_ * hh, -c * hh], 1)
        sk["head_top"] = sk["head"] + up
        sk["nose"] = self._face_point(sk, 0.0, 0.20 * hh, 1.05)
        return sk

    def _face_point(self, sk, phi, v, depth=0.95):
        """A face feature at horizontal angle phi on the head's ellipsoid, v below the
        centre: it slides with the turn (yaw) and the nod, and rolls with the head."""
        b = self.b
        u = b["head_r"] * depth * np.sin(phi + sk["yaw"])
        vv = v + 1.2 * sk["nod"]
        c, s = np.cos(sk["roll"]), np.sin(sk["roll"])
        return sk["head"] + np.stack([c * u - s * vv, s * u + c * vv], 1)

    def points(self, J) -> np.ndarray:
        """(T, len(POINTS), 2) float64 pixel positions: x right, y down, the image's top
        left corner at (0, 0) and pixel k spanning [k, k + 1) (MediaPipe's convention
        times the size); points may lie outside the frame (hips of a close framing)."""
        sk = self.skeleton(J)
        pts = [sk["head_top"], sk["nose"], sk["neck"], sk["r"]["sh"], sk["l"]["sh"],
               sk["r"]["el"], sk["l"]["el"], sk["r"]["wr"], sk["l"]["wr"], sk["r"]["tip"],
               sk["l"]["tip"], sk["r_hip"], sk["l_hip"]]
        p = np.stack(pts, 1)
        out = np.empty_like(p)
        out[..., 0] = (p[..., 0] * self.sc + self.ox + 1.0) * self.size / 2.0
        out[..., 1] = (p[..., 1] * self.sc + self.oy + 1.0) * self.size / 2.0
        return out

    # ---- rasterising --------------------------------------------------------------
    def _grid(self, x0, x1, y0, y1):
        """Crop covering the union of the boxes (body units, arrays over frames), 2-pixel
        margin: (row slice, column slice, X (1, 1, w), Y (1, h, 1))."""
        n = self.size
        to_c = lambda v: (v * self.sc + self.ox + 1) * n / 2     # noqa: E731
        to_r = lambda v: (v * self.sc + self.oy + 1) * n / 2     # noqa: E731
        c0 = max(0, int(math.floor(to_c(float(np.min(x0))))) - 2)
        c1 = min(n, int(math.ceil(to_c(float(np.max(x1))))) + 2)
        r0 = max(0, int(math.floor(to_r(float(np.min(y0))))) - 2)
        r1 = min(n, int(math.ceil(to_r(float(np.max(y1))))) + 2)
        if c0 >= c1 or r0 >= r1:
            return None
        return (slice(r0, r1), slice(c0, c1), self.xs[None, None, c0:c1], self.ys[None, r0:r1, None])

    def _paint(self, img, g, d, color, shade=None, part=None):
        """Composite `color` (3,) or (T, h, w, 3), times `shade`, with the coverage of the
        signed distance d; -> the coverage (T, h, w)."""
        a = np.clip(np.float32(0.5) - d * self.inv_px, 0.0, 1.0)
        reg = img[:, g[0], g[1]]
        col = color if shade is None else shade[..., None] * color
        reg += a[..., None] * (col - reg)
        if part is not None and self._labels is not None:
            lab = self._labels[:, g[0], g[1]]
            lab[a > 0.5] = part
        return a

    def _capsule_d(self, g, p, q, r0, r1):
        """Signed distance to tapered capsules p -> q (T, 2) and the unit normal's (x, y)."""
        X, Y = g[2], g[3]
        px, py = _col(p[:, 0]), _col(p[:, 1])
        bx, by = _col(q[:, 0] - p[:, 0]), _col(q[:, 1] - p[:, 1])
        ax, ay = X - px, Y - py
        h = np.clip((ax * bx + ay * by) / np.maximum(bx * bx + by * by, 1e-12), 0.0, 1.0)
        dx, dy = ax - bx * h, ay - by * h
        dist = np.sqrt(dx * dx + dy * dy)
        r = np.float32(r0) + np.float32(r1 - r0) * h if np.ndim(r0) == 0 else _col(r0) + _col(r1 - r0) * h
        inv = 1.0 / np.maximum(r, 1e-6)
        return dist - r, dx * inv, dy * inv

    def capsule(self, img, p, q, r0, r1, color, part=None, rim=0.0):
        rm = float(np.max(np.maximum(r0, r1)))
        g = self._grid(np.minimum(p[:, 0], q[:, 0]) - rm, np.maximum(p[:, 0], q[:, 0]) + rm,
                       np.minimum(p[:, 1], q[:, 1]) - rm, np.maximum(p[:, 1], q[:, 1]) + rm)
        if g is None:
            return
        d, nx, ny = self._capsule_d(g, p, q, r0, r1)
        shade = _lit(nx, ny)
        if rim:        # a darker rim where the edge turns away: an arm reads against the shirt
            shade = shade * (1.0 - 0.35 * np.clip((d + np.float32(rim)) * self.inv_px + 0.5, 0, 1))
        self._paint(img, g, d, color, shade, part)

    def _ellipse_d(self, g, c, ra, rb, ang):
        X, Y = g[2] - _col(c[:, 0]), g[3] - _col(c[:, 1])
        cs, sn = _col(np.cos(ang)), _col(np.sin(ang))
        u = X * cs + Y * sn
        v = Y * cs - X * sn
        ira, irb = 1.0 / _col(ra), 1.0 / _col(rb)
        ua, vb = u * ira, v * irb
        k0 = np.sqrt(ua * ua + vb * vb)
        k1 = np.sqrt((ua * ira) ** 2 + (vb * irb) ** 2)
        d = k0 * (k0 - 1.0) / np.maximum(k1, 1e-6)
        return d, u, v, ua, vb, cs, sn

    def ellipse(self, img, c, ra, rb, ang, color, part=None, cut=None, shade=True, bumps=0.0):
        """Ellipses at c (T, 2), semi-axes ra (along the angle ang (T,)) and rb (scalars or
        (T,)).  `cut` = (offset, bend): keep only v < offset + bend * u^2 / ra (a hair
        fringe); `bumps`: a wavy outline of that depth (curly hair)."""
        rm = float(np.max(np.maximum(ra, rb))) * (1.0 + 2 * bumps)
        g = self._grid(c[:, 0] - rm, c[:, 0] + rm, c[:, 1] - rm, c[:, 1] + rm)
        if g is None:
            return
        d, u, v, ua, vb, cs, sn = self._ellipse_d(g, c, ra, rb, np.broadcast_to(ang, (len(c),)))
        if bumps:
            d = d - np.float32(bumps * float(np.max(ra))) * (0.5 + 0.5 * np.cos(np.arctan2(vb, ua) * 11.0))
        if cut is not None:
            d = np.maximum(d, v - _col(cut[0]) - _col(cut[1] / np.asarray(ra)) * u * u)
        sh = None
        if shade:
            sh = _lit(0.8 * (ua * cs - vb * sn), 0.8 * (ua * sn + vb * cs))
        self._paint(img, g, d, color, sh, part)

    def torso(self, img, sk):
        """The shirt (and trousers below the hips): a trapezoid rounded at the top,
        smoothly joined to shoulder caps that follow the shrug, with a neckline, a
        cloth pattern that moves with the body, and cylinder shading; returns nothing,
        keeps the coverage in self._torso_cov for the arms' contact shadows."""
        b, lk = self.b, self.look
        xc, top = sk["xc"], sk["sy"] - 0.02
        w, flare = b["torso_w"], b["torso_flare"]
        wmax = w + flare * 2.5 + 0.15
        g = self._grid(xc - wmax - 0.1, xc + wmax + 0.1, top - 0.25, np.full_like(top, 2.0))
        if g is None:
            return
        X, Y = g[2], g[3]
        pvx, pvy = _col(xc), _col(sk["hip_y"])
        ct, st = _col(np.cos(sk["tilt"])), _col(np.sin(sk["tilt"]))
        dX, dY = X - pvx, Y - pvy
        lx = ct * dX + st * dY                  # torso-local: x from the midline
        ly = -st * dX + ct * dY + pvy - _col(top)   # y from the torso top
        rc = np.float32(0.12)
        wy = np.float32(w) + np.float32(flare) * ly
        ds = np.abs(lx) - wy + rc
        dt = -ly + rc
        d = np.sqrt(np.maximum(ds, 0) ** 2 + np.maximum(dt, 0) ** 2) + np.minimum(np.maximum(ds, dt), 0) - rc
        # shoulder caps at the (shrugged) shoulders, smoothly merged (k = 0.06)
        for side in ("r", "l"):
            sh = sk[side]["sh"]
            dxs, dys = X - _col(sh[:, 0]), Y - _col(sh[:, 1] + 0.01)
            dc = np.sqrt(dxs * dxs + dys * dys) - np.float32(b["arm_r"] * 1.25)
            k = np.float32(0.06)
            hm = np.clip(0.5 + 0.5 * (dc - d) / k, 0.0, 1.0)
            d = dc + (d - dc) * hm - k * hm * (1.0 - hm)
        # the neckline: a round cut around the base of the neck
        nr = np.float32(b["neck_r"] * 1.5 * lk["neckline"])
        dn = np.sqrt(lx * lx + (ly + np.float32(0.01)) ** 2) - nr
        d = np.maximum(d, -dn)
        per = np.float32(0.11)
        soft = max(self.px, 0.012)
        if lk["pattern"] == "stripes_v":
            m = np.clip(0.5 + np.cos(np.float32(2 * np.pi) * lx / per) / np.float32(soft * 20), 0, 1)
        elif lk["pattern"] == "stripes_h":
            m = np.clip(0.5 + np.cos(np.float32(2 * np.pi) * ly / per) / np.float32(soft * 20), 0, 1)
        elif lk["pattern"] == "checks":
            m = (np.clip(0.5 + np.cos(np.float32(2 * np.pi) * lx / per) / np.float32(soft * 20), 0, 1)
                 + np.clip(0.5 + np.cos(np.float32(2 * np.pi) * ly / per) / np.float32(soft * 20), 0, 1)) * 0.5
        elif lk["pattern"] == "dots":
            qx = lx - per * np.round(lx / per)
            qy = ly - per * np.round(ly / per)
            m = np.clip(0.5 - (np.sqrt(qx * qx + qy * qy) - np.float32(0.022)) / np.float32(soft), 0, 1)
        else:
            m = None
        col = self.shirt if m is None else self.shirt + m[..., None] * (self.pattern_col - self.shirt)
        hip = np.float32(b["torso_len"] + 0.02)
        below = np.clip((ly - hip) / np.float32(max(self.px, 0.01)) + 0.5, 0, 1)[..., None]
        col = col + below * (self.trousers - col)
        nx = np.clip(lx / np.maximum(wy + np.float32(0.05), 0.1), -1, 1) * np.float32(0.85)
        shade = _lit(nx, np.float32(-0.15) + 0 * nx)
        # a belt line and the shadow of the head and neck below the neckline
        shade = shade * (1.0 - 0.35 * np.exp(-((ly - hip) / np.float32(0.02)) ** 2))
        shade = shade * (1.0 - 0.25 * np.exp(-(np.maximum(dn, 0) / np.float32(0.05)) ** 2))
        a = self._paint(img, g, d, col, shade, _P["torso"])
        self._torso_cov = np.zeros(img.shape[:3], np.float32)
        self._torso_cov[:, g[0], g[1]] = a

    def contact_shadow(self, img, sk, side):
        """A soft shadow of the arm on the shirt, down and right of it (the light is at the
        upper left), where the shirt is."""
        b = self.b
        a = sk[side]
        off = np.array([0.03, 0.04])
        sh, el, wr = a["sh"] + off, a["el"] + off, a["wr"] + off
        hc = a["wr"] + a["hd"] * b["palm_len"] + off
        soft = 0.045
        pts = np.stack([sh, el, wr, hc], 0)
        g = self._grid(pts[..., 0].min(0) - 0.15, pts[..., 0].max(0) + 0.15,
                       pts[..., 1].min(0) - 0.15, pts[..., 1].max(0) + 0.15)
        if g is None:
            return
        d1, _, _ = self._capsule_d(g, sh, el, b["arm_r"], b["arm_r"] * 0.9)
        d2, _, _ = self._capsule_d(g, el, wr, b["fore_r"], b["fore_r"] * 0.9)
        d3, _, _ = self._capsule_d(g, hc, hc, b["palm_w"] * 1.2, b["palm_w"] * 1.2)
        d = np.minimum(np.minimum(d1, d2), d3)
        s = np.float32(0.42) * np.clip(0.5 - d / np.float32(2 * soft), 0, 1) ** 2
        s *= self._torso_cov[:, g[0], g[1]]
        img[:, g[0], g[1]] *= (1.0 - s)[..., None]

    def hand(self, img, sk, side):
        """Palm and five fingers: the fingers fan out and extend as the hand opens
        (`open` 0 fist .. 1 spread), the palm narrows and the thumb swaps sides as it turns
        about the forearm (`turn`, 0 = palm to the camera)."""
        b = self.b
        a = sk[side]
        wr, hd, opn, turn = a["wr"], a["hd"], a["open"], a["turn"]
        bn = np.stack([-hd[:, 1], hd[:, 0]], 1)                  # across the hand
        ct = np.cos(turn)
        width = b["palm_w"] * (0.40 + 0.60 * np.abs(ct))
        across = b["palm_w"] * ct                                 # finger bases, foreshortened
        ext = 0.35 + 0.65 * opn
        base = wr + hd * (0.92 * b["palm_len"])
        P, Q = [], []
        for k in range(4):
            fan = _FAN[k] * opn
            c, s = np.cos(fan), np.sin(fan)
            dirn = np.stack([c * hd[:, 0] - s * hd[:, 1], s * hd[:, 0] + c * hd[:, 1]], 1)
            p = base + bn * (_FINGER_POS[k] * across)[:, None]
            P.append(p)
            Q.append(p + dirn * (b["finger_len"] * _FINGER[k] * ext)[:, None])
        # the thumb: on the side of the palm that faces the body's midline when the palm
        # faces the camera, the other side when the back of the hand does
        ts = -a["s"] * np.sign(ct + 1e-9)
        ang = ts * (0.45 + 0.55 * opn)             # splayed away from the fingers as it opens
        c, s = np.cos(ang), np.sin(ang)
        tdir = np.stack([c * hd[:, 0] - s * hd[:, 1], s * hd[:, 0] + c * hd[:, 1]], 1)
        tp = wr + hd * (0.30 * b["palm_len"]) + bn * (ts * 0.85 * b["palm_w"] * np.maximum(np.abs(ct), 0.3))[:, None]
        P.append(tp)
        Q.append(tp + tdir * (0.62 * b["finger_len"] * (0.6 + 0.4 * opn))[:, None])
        pc = wr + hd * (0.5 * b["palm_len"])
        allp = np.concatenate([np.stack(Q, 0), pc[None], wr[None]], 0)
        rm = b["palm_w"] + b["finger_r"]
        g = self._grid(allp[..., 0].min(0) - rm, allp[..., 0].max(0) + rm,
                       allp[..., 1].min(0) - rm, allp[..., 1].max(0) + rm)
        if g is None:
            return
        ang_h = np.arctan2(hd[:, 1], hd[:, 0])
        dp, u, v, ua, vb, cs, sn = self._ellipse_d(g, pc, 0.56 * b["palm_len"], width, ang_h)
        df = None
        for p, q in zip(P, Q):
            dk, nxk, nyk = self._capsule_d(g, p, q, b["finger_r"], b["finger_r"] * 0.85)
            if df is None:
                df, fx, fy = dk, nxk, nyk
            else:
                closer = dk < df
                df = np.where(closer, dk, df)
                fx = np.where(closer, nxk, fx)
                fy = np.where(closer, nyk, fy)
        palm_shade = _lit(0.7 * (ua * cs - vb * sn), 0.7 * (ua * sn + vb * cs))
        # fingers over the palm show their outlines: each finger is lit as its own cylinder
        fshade = _lit(fx, fy)
        on_f = df < dp + np.float32(0.3 * b["finger_r"])
        shade = np.where(on_f, fshade, palm_shade)
        d = np.minimum(dp, df)
        self._paint(img, g, d, self.skin, shade, _P[side + "_hand"])

    def _head(self, img, sk):
        b, lk = self.b, self.look
        hr, hh, roll, yaw = b["head_r"], sk["hh"], sk["roll"], sk["yaw"]
        hc = sk["head"]
        style = lk["hair_style"]
        c, s = np.cos(roll), np.sin(roll)

        def at(lx, ly):
            lx = np.broadcast_to(lx, roll.shape)
            return hc + np.stack([c * lx - s * ly, s * lx + c * ly], 1)
        # ears (the face hides the one turned away)
        for phi in (-np.pi / 2, np.pi / 2):
            self.ellipse(img, self._face_point(sk, phi, 0.05 * hh, 0.97), 0.16 * hr, 0.26 * hh,
                         roll, self.skin * np.float32(0.92), _P["head"])
        self.ellipse(img, hc, hr, hh, roll, self.skin, _P["head"])
        # eyes: whites, irises; brows
        for phi in (-0.42, 0.42):
            squeeze = np.clip(np.cos(phi + yaw), 0.2, 1.0)
            e = self._face_point(sk, phi, -0.04 * hh)
            self.ellipse(img, e, 0.17 * hr * squeeze, 0.10 * hr, roll, self.white, _P["head"], shade=False)
            self.ellipse(img, self._face_point(sk, phi, -0.04 * hh, 0.99),
                         0.085 * hr * squeeze, 0.095 * hr, roll, self.dark, _P["head"], shade=False)
            self.ellipse(img, self._face_point(sk, phi, -0.24 * hh), 0.20 * hr * squeeze, 0.035 * hr,
                         roll, self.hair * np.float32(0.8), _P["head"], shade=False)
        # nose: a shaded ridge, darker on the side away from the light
        self.ellipse(img, self._face_point(sk, 0.0, 0.17 * hh, 1.0), 0.075 * hr, 0.14 * hh, roll,
                     self.skin * np.float32(0.86), _P["head"])
        # mouth: lips and the opening that follows the syllable envelope
        mo = sk["mouth"]
        mc = self._face_point(sk, 0.0, 0.50 * hh)
        wy = 0.30 * hr * (0.55 + 0.45 * np.cos(yaw))
        self.ellipse(img, mc, wy, (0.07 + 0.16 * mo) * hr, roll, self.lips, _P["head"], shade=False)
        self.ellipse(img, mc, 0.75 * wy, np.maximum(0.13 * mo * hr, 1e-4), roll, self.mouth_in,
                     _P["head"], shade=False)
        # the hair cap with a fringe; the parting slides with the turn
        if style != "bald":
            hcap = at(-0.10 * hr * np.sin(yaw), -0.05 * hh)
            self.ellipse(img, hcap, hr * 1.07, hh * 1.04, roll, self.hair, _P["hair"],
                         cut=(-0.36 * hh, 0.35 * hh), bumps=0.05 if style == "curly" else 0.0)

    def _hair_back(self, img, sk):
        b, style = self.b, self.look["hair_style"]
        hr, hh = b["head_r"], sk["hh"]
        hc = sk["head"]
        if style == "long":
            bottom = hc + np.stack([np.zeros_like(sk["xc"]), np.full_like(sk["xc"], hh + 0.28)], 1)
            self.capsule(img, hc, bottom, hr * 1.12, hr * 0.95, self.hair * np.float32(0.85), _P["hair"])
        elif style == "bun":
            c, s = np.cos(sk["roll"]), np.sin(sk["roll"])
            top = hc + np.stack([s * hh * 1.05, -c * hh * 1.05], 1)
            self.ellipse(img, top, 0.45 * hr, 0.40 * hr, sk["roll"], self.hair, _P["hair"])
        elif style == "curly":
            self.ellipse(img, hc + np.array([0.0, -0.02]), hr * 1.22, hh * 1.12, sk["roll"],
                         self.hair * np.float32(0.9), _P["hair"], bumps=0.06)

    def draw(self, J, parts: bool = False):
        """uint8 frames (T, H, W, 3) of joint rows J (T, n); with parts, also the part label
        map (T, H, W) uint8 (PARTS: what covers each pixel's centre)."""
        b = self.b
        sk = self.skeleton(J)
        T = len(sk["xc"])
        img = np.repeat(self.bg[None], T, axis=0)
        self._labels = np.zeros((T, self.size, self.size), np.uint8) if parts else None
        self._hair_back(img, sk)
        self.capsule(img, sk["neck_base"], self._head_point_below(sk), b["neck_r"], b["neck_r"] * 0.95,
                     self.skin * np.float32(0.88), _P["neck"])
        self.torso(img, sk)
        for side in ("r", "l"):
            self.contact_shadow(img, sk, side)
        self._head(img, sk)
        edge = 1.0 * self.px + 0.008
        for side in ("r", "l"):
            a = sk[side]
            self.capsule(img, a["sh"], a["el"], b["arm_r"], b["arm_r"] * 0.9, self.sleeve,
                         _P[side + "_upper_arm"], rim=edge)
            self.capsule(img, a["el"], a["wr"], b["fore_r"] * 1.05, b["fore_r"] * 0.85, self.fore,
                         _P[side + "_forearm"], rim=edge if self.look["long_sleeves"] else 0.0)
            self.hand(img, sk, side)
        out = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
        labels, self._labels = self._labels, None
        return (out, labels) if parts else out

    def _head_point_below(self, sk):
        c, s = np.cos(sk["roll"]), np.sin(sk["roll"])
        v = 0.55 * sk["hh"]
        return sk["head"] + np.stack([-s * v, c * v], 1)

    def frames(self, J):
        """Yield (start index, uint8 frames (t, H, W, 3)) chunk by chunk."""
        J = np.asarray(J, np.float64)
        for k in range(0, len(J), self.chunk):
            yield k, self.draw(J[k:k + self.chunk])
