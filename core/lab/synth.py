"""Synthetic talking speakers whose gestures are caused by their audio.

Versions 2 and 3 speak with a formant synthesizer driven by a random timeline of
syllables; version 4 speaks sentences with espeak-ng and flite (synth_speech.py) and
places the same gestures from the timeline detected in that speech.
Details: docs/ARCHITECTURE.md, "core/lab/synth.py".
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import shutil
import sys
import time

import numpy as np

from ..errors import AngieInputError
from ..writer import write_png
from . import synth_draw, synth_speech
from .synth_draw import LOOK_SETS, LOOKS, POINTS, TRAIN_LOOKS, UNSEEN_LOOKS  # noqa: F401
from .synth_speech import TRAIN_VOICES, UNHEARD_VOICES, VOICE_SETS  # noqa: F401

SAMPLE_RATE = 16000
FORMAT = "angie-synth"
VERSION = 3
#: the versions `--version` can render: 2 is the footage the shipped tiny model was trained
#: on (tools/make_sample_model.py asks for it), kept byte-identical; 4 speaks real
#: synthesized speech (espeak-ng, flite) and places the gestures from its detected timeline
VERSIONS = (2, 3, 4)

JOINTS = ("head_dx", "head_dy", "head_roll", "torso_lean", "breath",
          "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist", "mouth")
_J = {n: i for i, n in enumerate(JOINTS)}
# Version 3 adds: head turn, torso sway about the hips (radians), shoulder shrugs (image
# half-widths, up), hand opening (0 fist .. 1 spread) and turn about the forearm
# (radians, 0 = palm to the camera).
JOINTS_V3 = JOINTS + ("head_yaw", "torso_tilt", "r_shrug", "l_shrug", "r_hand_open",
                      "l_hand_open", "r_hand_turn", "l_hand_turn")
# hand opening and palm turn (towards the camera) of a stroke of amplitude 1 per kind
HAND_OPEN = {"up": 0.7, "sweep": 1.0, "flick": 0.5, "raise": 0.8, "baton": 0.3}
HAND_TURN = {"up": 0.3, "sweep": 1.0, "flick": 0.5, "raise": 0.6, "baton": 0.2}
HAND_REST = {"open": 0.25, "turn": 1.15}

# Angles (radians).  An arm segment's absolute angle is measured from straight down,
# positive away from the body's midline; the shoulder joint is the upper arm's absolute
# angle, the elbow the forearm's angle relative to the upper arm, the wrist the hand's
# relative to the forearm.  The speaker's right arm is on the image's left.
REST = {"shoulder": 0.18, "elbow": -1.35, "wrist": -0.15}

# Joint changes (shoulder, elbow, wrist) of a stroke of amplitude 1.
STROKES = {
    "up": (0.45, -1.75, -0.40),      # hand rises in front of the chest
    "sweep": (0.45, 1.55, 0.35),     # forearm swings outwards, palm opening
    "flick": (0.15, -0.90, -0.90),   # small forearm lift with a wrist flick
    "raise": (0.80, -0.70, 0.20),    # whole arm lifts sideways
}
# A baton (McNeill's beat gesture) of amplitude 1: the small forearm lift and wrist
# flick a speaker makes on the unstressed syllables between strokes.
BATON = (0.10, -0.90, -0.80)

# Vowel formants (F1, F2, F3) in Hz for a scale of 1.
_VOWELS = np.array([[730, 1090, 2440], [530, 1840, 2480], [270, 2290, 3010],
                    [570, 840, 2410], [300, 870, 2240]], dtype=np.float64)


def _style(name, skin, shirt, shirt2, hair, bg1, bg2, pattern, sleeves, body, voice, gesture,
           look):
    return {"name": name, "look": look,
            "appearance": {"skin": skin, "shirt": shirt, "shirt_stripe": shirt2, "hair": hair,
                           "bg": [bg1, bg2], "bg_pattern": pattern, "long_sleeves": sleeves},
            "body": body, "voice": voice, "gesture": gesture}


SPEAKERS = [
    _style("right_upstrokes",
           skin=[0.90, 0.72, 0.58], shirt=[0.16, 0.33, 0.64], shirt2=[0.10, 0.22, 0.46],
           hair=[0.20, 0.12, 0.07], bg1=[0.82, 0.80, 0.70], bg2=[0.60, 0.66, 0.62],
           pattern="stripes", sleeves=False,
           body={"x": 0.0, "shoulder_y": -0.12, "head_r": 0.18, "head_aspect": 1.2,
                 "neck_len": 0.10, "neck_r": 0.065, "shoulder_w": 0.38, "torso_w": 0.44,
                 "torso_flare": 0.10, "upper_arm": 0.42, "forearm": 0.36, "arm_r": 0.068,
                 "fore_r": 0.055, "hand_r": 0.06, "hair_back": 1.06, "hair_drop": 0.0},
           voice={"f0": 115.0, "formant_scale": 1.0, "syll_rate": 4.8, "stress_every": [2, 4],
                  "phrase_sylls": [5, 12], "pause": [0.3, 1.2]},
           gesture={"arms": "right", "main_prob": 0.85, "strokes": {"up": 0.8, "flick": 0.2},
                    "amp": 1.0, "attack": 0.04, "decay": 0.14, "release": 0.25,
                    "baton": 0.55, "nod": 0.030, "roll": 0.05, "lean": 0.03, "breath": 0.004,
                    "breath_period": 4.0,
                    "turn": 0.22, "sway": 0.030, "shrug": 0.25},
           look="amber_blue_stripes"),
    _style("both_sweeps",
           skin=[0.56, 0.38, 0.27], shirt=[0.72, 0.20, 0.18], shirt2=[0.55, 0.13, 0.12],
           hair=[0.08, 0.06, 0.06], bg1=[0.35, 0.50, 0.58], bg2=[0.80, 0.74, 0.52],
           pattern="blobs", sleeves=True,
           body={"x": 0.0, "shoulder_y": -0.06, "head_r": 0.16, "head_aspect": 1.28,
                 "neck_len": 0.13, "neck_r": 0.055, "shoulder_w": 0.32, "torso_w": 0.37,
                 "torso_flare": 0.06, "upper_arm": 0.38, "forearm": 0.32, "arm_r": 0.058,
                 "fore_r": 0.048, "hand_r": 0.052, "hair_back": 1.25, "hair_drop": 0.16},
           voice={"f0": 205.0, "formant_scale": 1.15, "syll_rate": 4.2, "stress_every": [3, 5],
                  "phrase_sylls": [6, 14], "pause": [0.3, 1.2]},
           gesture={"arms": "both", "main_prob": 1.0, "strokes": {"sweep": 1.0},
                    "amp": 0.85, "attack": 0.04, "decay": 0.20, "release": 0.30,
                    "baton": 0.45, "nod": 0.020, "roll": 0.0, "lean": 0.0, "breath": 0.004,
                    "breath_period": 3.4,
                    "turn": 0.15, "sway": 0.020, "shrug": 0.35},
           look="umber_red"),
    _style("left_flicks",
           skin=[0.78, 0.60, 0.44], shirt=[0.85, 0.70, 0.22], shirt2=[0.70, 0.55, 0.14],
           hair=[0.45, 0.28, 0.12], bg1=[0.50, 0.42, 0.55], bg2=[0.72, 0.70, 0.78],
           pattern="tiles", sleeves=False,
           body={"x": 0.04, "shoulder_y": -0.10, "head_r": 0.19, "head_aspect": 1.12,
                 "neck_len": 0.08, "neck_r": 0.07, "shoulder_w": 0.40, "torso_w": 0.47,
                 "torso_flare": 0.12, "upper_arm": 0.40, "forearm": 0.35, "arm_r": 0.072,
                 "fore_r": 0.058, "hand_r": 0.062, "hair_back": 1.04, "hair_drop": 0.0},
           voice={"f0": 140.0, "formant_scale": 1.05, "syll_rate": 5.6, "stress_every": [2, 3],
                  "phrase_sylls": [4, 10], "pause": [0.3, 1.0]},
           gesture={"arms": "left", "main_prob": 0.8, "strokes": {"flick": 0.7, "up": 0.3},
                    "amp": 0.8, "attack": 0.032, "decay": 0.10, "release": 0.22,
                    "baton": 0.60, "nod": 0.035, "roll": 0.06, "lean": 0.02, "breath": 0.004,
                    "breath_period": 4.5,
                    "turn": 0.25, "sway": 0.035, "shrug": 0.20},
           look="tan_mustard_checks"),
    _style("alternating_raises",
           skin=[0.95, 0.80, 0.70], shirt=[0.38, 0.24, 0.52], shirt2=[0.28, 0.16, 0.40],
           hair=[0.80, 0.66, 0.40], bg1=[0.62, 0.74, 0.60], bg2=[0.40, 0.52, 0.40],
           pattern="stripes", sleeves=True,
           body={"x": -0.03, "shoulder_y": -0.08, "head_r": 0.17, "head_aspect": 1.22,
                 "neck_len": 0.11, "neck_r": 0.06, "shoulder_w": 0.35, "torso_w": 0.41,
                 "torso_flare": 0.08, "upper_arm": 0.40, "forearm": 0.34, "arm_r": 0.064,
                 "fore_r": 0.052, "hand_r": 0.056, "hair_back": 1.15, "hair_drop": 0.08},
           voice={"f0": 170.0, "formant_scale": 1.1, "syll_rate": 4.5, "stress_every": [2, 4],
                  "phrase_sylls": [5, 11], "pause": [0.4, 1.2]},
           gesture={"arms": "alternate", "main_prob": 1.0, "strokes": {"raise": 0.6, "up": 0.4},
                    "amp": 0.95, "attack": 0.04, "decay": 0.17, "release": 0.28,
                    "baton": 0.50, "nod": 0.025, "roll": 0.04, "lean": 0.025, "breath": 0.004,
                    "breath_period": 3.8,
                    "turn": 0.20, "sway": 0.030, "shrug": 0.30},
           look="rose_purple_bands"),
]


def speaker_style(i: int) -> dict:
    """SPEAKERS[i], or for i beyond the list a procedural variation of one of them
    (deterministic in i)."""
    if i < 0:
        raise AngieInputError(f"speaker index {i} must be >= 0")
    if i < len(SPEAKERS):
        return copy.deepcopy(SPEAKERS[i])
    rng = np.random.default_rng(np.random.SeedSequence([7919, i]))
    s = copy.deepcopy(SPEAKERS[i % len(SPEAKERS)])
    s["name"] = f"{s['name']}_var{i}"
    s["look"] = TRAIN_LOOKS[i % len(TRAIN_LOOKS)]
    ap = s["appearance"]
    for k in ("skin", "shirt", "shirt_stripe", "hair"):
        ap[k] = [float(np.clip(c + rng.uniform(-0.12, 0.12), 0.03, 0.97)) for c in ap[k]]
    ap["bg"] = [[float(c) for c in rng.uniform(0.25, 0.9, 3)] for _ in range(2)]
    ap["bg_pattern"] = ["stripes", "blobs", "tiles"][int(rng.integers(3))]
    ap["long_sleeves"] = bool(rng.integers(2))
    b = s["body"]
    for k in ("head_r", "neck_len", "shoulder_w", "torso_w", "upper_arm", "forearm"):
        b[k] = float(b[k] * rng.uniform(0.92, 1.08))
    b["x"] = float(rng.uniform(-0.06, 0.06))
    v = s["voice"]
    v["f0"] = float(rng.uniform(100, 230))
    v["syll_rate"] = float(rng.uniform(4.0, 6.0))
    g = s["gesture"]
    g["arms"] = ["right", "left", "both", "alternate"][int(rng.integers(4))]
    g["main_prob"] = 1.0 if g["arms"] in ("both", "alternate") else float(rng.uniform(0.7, 0.9))
    g["amp"] = float(rng.uniform(0.7, 1.0))
    g["decay"] = float(rng.uniform(0.10, 0.22))
    return s


_STYLE_BY_INDEX = speaker_style


# --------------------------------------------------------------------------- timeline

def _timeline(style: dict, rng: np.random.Generator, seconds: float) -> dict:
    """Phrases of syllables and pauses; every number the audio and motion need."""
    v = style["voice"]
    rate = float(v["syll_rate"])
    se_lo, se_hi = v["stress_every"]
    ps_lo, ps_hi = v["phrase_sylls"]
    pa_lo, pa_hi = v["pause"]
    syl = []          # dicts
    phrases = []
    pauses = []
    t = float(rng.uniform(0.3, 0.7))
    pauses.append([0.0, t])
    end_limit = seconds - 0.15
    done = False
    while not done:
        n = int(rng.integers(ps_lo, ps_hi + 1))
        gain = float(rng.uniform(0.55, 1.0))
        f0_offset = float(rng.uniform(0.94, 1.06))
        next_stress = int(rng.integers(0, 2))
        start = t
        cur = []
        for k in range(n):
            stressed = k == next_stress
            if stressed:
                next_stress += int(rng.integers(se_lo, se_hi + 1))
            dur = float(rng.uniform(0.75, 1.25)) / rate * (1.35 if stressed else 1.0)
            emph = float(rng.uniform(0.85, 1.15)) if stressed else float(rng.uniform(0.35, 0.55))
            unvoiced = (not stressed) and rng.random() < 0.12
            burst = rng.random() < (0.3 if stressed else 0.45)
            cur.append({"onset": t, "dur": dur, "stressed": bool(stressed),
                        "amp": gain * emph, "unvoiced": bool(unvoiced), "burst": bool(burst),
                        "vowel": int(rng.integers(len(_VOWELS))),
                        "accent": float(rng.uniform(0.18, 0.30)) if stressed
                        else float(rng.uniform(-0.03, 0.03))})
            t += dur
            if t > end_limit:
                cur.pop()
                t -= dur
                done = True
                break
        if not cur:
            break
        pend = cur[-1]["onset"] + cur[-1]["dur"]
        for s in cur:       # declination along the phrase
            for key, tt in (("f0_a", s["onset"]), ("f0_b", s["onset"] + s["dur"])):
                s[key] = v["f0"] * f0_offset * (1.08 - 0.18 * (tt - start) / max(pend - start, 1e-3))
        syl.extend(cur)
        phrases.append([start, pend])
        t = pend
        if done:
            break
        pause = float(rng.uniform(pa_lo, pa_hi))
        if t + pause > end_limit:
            break
        pauses.append([t, t + pause])
        t += pause
    if phrases:
        last = phrases[-1][1]
        if seconds - last > 1e-6:
            pauses.append([last, float(seconds)])
    else:
        pauses = [[0.0, float(seconds)]]
    beats = [s for s in syl if s["stressed"]]
    return {"syllables": syl, "phrases": phrases, "pauses": pauses,
            "beats": [b["onset"] for b in beats], "beat_amps": [b["amp"] for b in beats]}


# --------------------------------------------------------------------------- audio

def _raised(x):
    return 0.5 - 0.5 * np.cos(np.pi * np.clip(x, 0.0, 1.0))


def _synth_audio(style: dict, tl: dict, n_samples: int, rng: np.random.Generator):
    """(audio float32 (n,), articulation envelope float64 (n,) for the mouth)."""
    sr = SAMPLE_RATE
    v = style["voice"]
    fs = float(v["formant_scale"])
    out = np.zeros(n_samples, np.float64)
    art = np.zeros(n_samples, np.float64)
    g_form = np.array([1.0, 0.55, 0.25])
    bw = np.array([90.0, 110.0, 150.0]) * fs
    for s in tl["syllables"]:
        n0 = int(round(s["onset"] * sr))
        N = min(int(round(s["dur"] * sr)), n_samples - n0)
        if N <= 8:
            continue
        u = np.arange(N) / sr
        dur = N / sr
        rel = min(0.06, 0.35 * dur)
        env = _raised(u / 0.008) * (1.0 - 0.3 * u / dur) * _raised((dur - u) / rel)
        amp = s["amp"]
        if s["unvoiced"]:
            noise = rng.standard_normal(N)
            spec = np.fft.rfft(noise)
            f = np.fft.rfftfreq(N, 1.0 / sr)
            fc = 3500.0 * fs
            spec *= np.exp(-0.5 * ((f - fc) / 1200.0) ** 2)
            sig = np.fft.irfft(spec, N)
            sig /= np.sqrt(np.mean(sig ** 2)) + 1e-9
            sig *= 0.7 + 0.3 * np.sin(2 * np.pi * rng.uniform(25, 40) * u)
            sig *= 0.35
        else:
            f0 = s["f0_a"] + (s["f0_b"] - s["f0_a"]) * u / dur
            f0 = f0 * (1.0 + s["accent"] * np.sin(np.pi * u / dur))
            f0 = f0 * (1.0 + 0.01 * np.sin(2 * np.pi * 5.5 * u + rng.uniform(0, 6.283)))
            phase = 2 * np.pi * np.cumsum(f0) / sr + rng.uniform(0, 6.283)
            fm = float(np.mean(f0))
            K = max(1, int(5500.0 / fm))
            k = np.arange(1, K + 1, dtype=np.float64)
            fk = k * fm
            F = _VOWELS[s["vowel"]] * fs
            H = (0.04 + (g_form[None, :] / (1.0 + ((fk[:, None] - F[None, :]) / bw[None, :]) ** 2))
                 .sum(1)) / (1.0 + fk / 900.0)
            H = H / np.sqrt(0.5 * np.sum(H ** 2))
            # sum_k H_k sin(k phase) by Clenshaw's recurrence (sin(k p) = U_{k-1}(cos p) sin p)
            c2 = 2.0 * np.cos(phase)
            b1 = np.zeros(N)
            b2 = np.zeros(N)
            for hk in H[::-1]:
                b1, b2 = hk + c2 * b1 - b2, b1
            sig = b1 * np.sin(phase)
        x = amp * env * sig
        art[n0:n0 + N] += amp * env * (0.6 if s["unvoiced"] else 1.0)
        if s["burst"] and not s["unvoiced"]:
            Lb = float(rng.uniform(0.02, 0.035))
            Nb = min(int(Lb * sr), N)
            ub = np.arange(Nb) / sr
            nb = np.diff(rng.standard_normal(Nb + 1))
            nb *= (1.0 - np.exp(-ub / 0.002)) * np.exp(-ub / 0.012) * 0.5
            x[:Nb] = x[:Nb] * _raised(ub / Lb) + amp * nb
        out[n0:n0 + N] += x
    out *= 0.16
    out += 1e-4 * rng.standard_normal(n_samples)       # a noise floor at -80 dB
    return np.clip(out, -0.99, 0.99).astype(np.float32), art


# --------------------------------------------------------------------------- motion

def _stroke_profile(u, attack, tau):
    """0 before -attack, raised-cosine rise to 1 at u = 0, then (1 + u/tau) e^(-u/tau)."""
    p = np.zeros_like(u)
    rise = (u >= -attack) & (u < 0)
    p[rise] = _raised((u[rise] + attack) / attack)
    post = u >= 0
    q = u[post] / tau
    p[post] = (1.0 + q) * np.exp(-q)
    return p


def _motion(style: dict, tl: dict, t: np.ndarray, art_frames: np.ndarray,
            rng: np.random.Generator, aux: dict | None = None):
    """Ground-truth joints (T, len(JOINTS)) at the frame times t, and per-beat info.
    `aux` (a dict) receives what version 3's extra joints are made from: per arm the
    summed stroke and baton profiles weighted by HAND_OPEN and HAND_TURN, the side the
    gestures lean to, and the phrase gate; filling it draws no random numbers, so the
    joints of a seed are those of version 2."""
    g = style["gesture"]
    T = len(t)
    J = np.zeros((T, len(JOINTS)), np.float64)
    # each stroke is released with its phrase: a raised cosine over `release` seconds
    # after the phrase's last syllable, so the arms are at rest in every pause
    rel = float(g["release"])
    ends = np.array([b for _, b in tl["phrases"]] or [np.inf])

    def released(tb):
        pe = ends[min(int(np.searchsorted(ends, tb - 1e-9)), len(ends) - 1)]
        return 1.0 - _raised((t - pe) / rel)

    names = sorted(g["strokes"])
    probs = np.array([g["strokes"][n] for n in names], np.float64)
    probs /= probs.sum()
    act = {"r": np.zeros((T, 3)), "l": np.zeros((T, 3))}
    a_sum = {"r": np.zeros(T), "l": np.zeros(T)}
    hand = {k: {"r": np.zeros(T), "l": np.zeros(T)} for k in ("open", "turn")}
    nod = np.zeros(T)
    beat_info = []
    alt = int(rng.integers(2))
    for tb, ab in zip(tl["beats"], tl["beat_amps"]):
        mode = g["arms"]
        if mode == "both":
            arms = ("r", "l")
        elif mode == "alternate":
            arms = ("r",) if alt % 2 == 0 else ("l",)
            alt += 1
        else:
            main = "r" if mode == "right" else "l"
            other = "l" if main == "r" else "r"
            arms = (main,) if rng.random() < float(g["main_prob"]) else (other,)
        kind = names[int(rng.choice(len(names), p=probs))]
        jitter = rng.uniform(0.85, 1.15, 3)
        a = float(g["amp"]) * ab
        gate = released(tb)
        p = _stroke_profile(t - tb, float(g["attack"]), float(g["decay"])) * gate
        vec = np.asarray(STROKES[kind]) * jitter
        for arm in arms:
            act[arm] += a * p[:, None] * vec[None, :]
            a_sum[arm] += a * p
            hand["open"][arm] += a * p * HAND_OPEN[kind]
            hand["turn"][arm] += a * p * HAND_TURN[kind]
        nod += ab * _stroke_profile(t - tb, float(g["attack"]), 0.6 * float(g["decay"])) * gate
        beat_info.append({"time": round(float(tb), 5), "amplitude": round(a, 5),
                          "arms": "both" if len(arms) == 2 else
                          ("right" if arms[0] == "r" else "left"), "stroke": kind})
    phase = float(rng.uniform(0, 2 * np.pi))
    # batons on the unstressed syllables of a phrase, by the arm(s) of the phrase's stroke
    # nearest in time (the main arm in a phrase without one); drawn after every stroke so
    # that the strokes and the breathing of a seed do not depend on them
    main = {"right": ("r",), "left": ("l",), "both": ("r", "l"), "alternate": ("r",)}[g["arms"]]
    beat_t = np.array([b["time"] for b in beat_info], np.float64)
    starts = np.array([a for a, _ in tl["phrases"]] or [0.0])
    beat_phrase = np.searchsorted(starts, beat_t + 1e-9) - 1       # phrase index of each stroke
    for s in tl["syllables"]:
        if s["stressed"]:
            continue
        ts = float(s["onset"])
        same = np.flatnonzero(beat_phrase == np.searchsorted(starts, ts + 1e-9) - 1)
        if same.size:
            b = beat_info[int(same[np.argmin(np.abs(beat_t[same] - ts))])]
            arms = {"both": ("r", "l"), "right": ("r",), "left": ("l",)}[b["arms"]]
        else:
            arms = main
        a = float(g["amp"]) * float(g.get("baton", 0.0)) * float(s["amp"])
        gate = released(ts)
        prof = _stroke_profile(t - ts, float(g["attack"]), 0.6 * float(g["decay"]))
        p = prof * gate
        vec = np.asarray(BATON) * rng.uniform(0.85, 1.15, 3)
        for arm in arms:
            act[arm] += a * p[:, None] * vec[None, :]
            hand["open"][arm] += a * p * HAND_OPEN["baton"]
            hand["turn"][arm] += a * p * HAND_TURN["baton"]
        nod += 0.5 * float(s["amp"]) * prof * gate
    lim = np.array([1.25 * max(abs(STROKES[n][c]) for n in names) + 1e-6 for c in range(3)])
    for arm, pre in (("r", "r_"), ("l", "l_")):
        d = lim * np.tanh(act[arm] / lim)
        J[:, _J[pre + "shoulder"]] = REST["shoulder"] + d[:, 0]
        J[:, _J[pre + "elbow"]] = REST["elbow"] + d[:, 1]
        J[:, _J[pre + "wrist"]] = REST["wrist"] + d[:, 2]
    side = np.tanh(a_sum["l"] - a_sum["r"])     # > 0: the left arm is busier
    J[:, _J["head_roll"]] = float(g["roll"]) * side
    J[:, _J["head_dx"]] = 0.25 * float(g["roll"]) * side
    J[:, _J["torso_lean"]] = float(g["lean"]) * side
    J[:, _J["head_dy"]] = float(g["nod"]) * np.tanh(nod)
    J[:, _J["breath"]] = float(g["breath"]) * np.sin(2 * np.pi * t / float(g["breath_period"]) + phase)
    J[:, _J["mouth"]] = np.clip(art_frames / 0.5, 0.0, 1.0) ** 0.7
    if aux is not None:
        aux.update(hand=hand, side=side)
    return J, beat_info


def _phrase_envelope(tl: dict, t: np.ndarray, values, rise: float, release: float):
    """sum_k values[k] * (a raised-cosine rise over `rise` s from phrase k's start, held,
    released over `release` s after its end): a posture taken for a phrase and dropped
    in the pause after it, still in the pause's interior."""
    out = np.zeros(len(t))
    for (a, b), v in zip(tl["phrases"], values):
        out += v * _raised((t - a) / rise) * (1.0 - _raised((t - b) / release))
    return out


def _motion_v3(style: dict, tl: dict, t: np.ndarray, beat_info: list, aux: dict,
               rng: np.random.Generator) -> np.ndarray:
    """Version 3's extra joints (T, len(JOINTS_V3) - len(JOINTS)), caused by the same
    audio events: the head turns and the torso sways per phrase (a posture drawn for each
    phrase, dropped in the pause after it) and towards the busier arm; the shoulders shrug
    on some stressed syllables (the speaker's `shrug` habit, twice as often on a phrase's
    last stroke); the hands open and turn their palms to the camera with each stroke and
    baton, and relax to a half-closed rest in pauses."""
    g = style["gesture"]
    T = len(t)
    rel = float(g["release"])
    n_ph = len(tl["phrases"])
    yaw_t = rng.uniform(-1.0, 1.0, n_ph)
    tilt_t = rng.uniform(-1.0, 1.0, n_ph)
    side = aux["side"]
    gate = _phrase_envelope(tl, t, np.ones(n_ph), 0.4, rel)
    yaw = float(g.get("turn", 0.2)) * (0.6 * _phrase_envelope(tl, t, yaw_t, 0.4, rel) + 0.4 * side * gate)
    tilt = float(g.get("sway", 0.03)) * (0.7 * _phrase_envelope(tl, t, tilt_t, 0.6, rel) + 0.3 * side * gate)
    ends = np.array([b for _, b in tl["phrases"]] or [np.inf])
    last_beat = {}
    for k, b in enumerate(beat_info):          # the last stroke of each phrase
        last_beat[int(np.searchsorted(ends, b["time"] - 1e-9))] = k
    last = set(last_beat.values())
    shrug = {"r": np.zeros(T), "l": np.zeros(T)}
    p_shrug = float(g.get("shrug", 0.25))
    for k, b in enumerate(beat_info):
        u = rng.random()
        if u >= min(1.0, p_shrug * (2.0 if k in last else 1.0)):
            continue
        tb = b["time"]
        pe = ends[min(int(np.searchsorted(ends, tb - 1e-9)), len(ends) - 1)]
        prof = _stroke_profile(t - tb, float(g["attack"]) * 2, float(g["decay"]) * 1.5)
        prof *= 1.0 - _raised((t - pe) / rel)
        a = 0.035 * float(b["amplitude"]) / max(float(g["amp"]), 1e-6)
        main = {"both": ("r", "l"), "right": ("r",), "left": ("l",)}[b["arms"]]
        for arm in ("r", "l"):
            shrug[arm] += a * prof * (1.0 if arm in main else 0.7)
    out = np.zeros((T, len(JOINTS_V3) - len(JOINTS)))
    out[:, 0] = yaw
    out[:, 1] = tilt
    out[:, 2] = 0.05 * np.tanh(shrug["r"] / 0.05)
    out[:, 3] = 0.05 * np.tanh(shrug["l"] / 0.05)
    for c, arm in ((4, "r"), (5, "l")):
        out[:, c] = HAND_REST["open"] + (1.0 - HAND_REST["open"]) * np.tanh(1.5 * aux["hand"]["open"][arm])
        out[:, c + 2] = HAND_REST["turn"] - 1.0 * np.tanh(1.5 * aux["hand"]["turn"][arm])
    return out


# --------------------------------------------------------------------------- drawing

def _background(style: dict, size: int) -> np.ndarray:
    """Static procedural background (H, W, 3) float32, a function of the style only."""
    ap = style["appearance"]
    seed = sum(ord(c) * (i + 1) for i, c in enumerate(style["name"]))
    rng = np.random.default_rng(np.random.SeedSequence([4201, seed]))
    xs = ((2 * np.arange(size) + 1) / size - 1).astype(np.float64)
    X, Y = np.meshgrid(xs, xs)
    pat = ap["bg_pattern"]
    if pat == "stripes":
        ang = rng.uniform(0.3, 1.2)
        v = np.sin(2 * np.pi * (X * np.cos(ang) + Y * np.sin(ang)) / rng.uniform(0.35, 0.55))
        m = 0.5 + 0.5 * np.tanh(2.0 * v)
    elif pat == "tiles":
        f = np.pi / rng.uniform(0.25, 0.4)
        m = 0.5 + 0.5 * np.tanh(2.5 * np.sin(f * X + 0.3) * np.sin(f * Y + 0.7))
    else:   # blobs: a few smooth random waves
        m = np.zeros_like(X)
        for _ in range(6):
            kx, ky = rng.normal(0, 3.0, 2)
            m += np.sin(kx * X + ky * Y + rng.uniform(0, 2 * np.pi))
        m = 0.5 + 0.5 * np.tanh(0.8 * m)
    c1 = np.asarray(ap["bg"][0], np.float64)
    c2 = np.asarray(ap["bg"][1], np.float64)
    img = c1 * (1 - m[..., None]) + c2 * m[..., None]
    img *= (1.0 - 0.12 * (X ** 2 + 0.5 * (Y + 0.2) ** 2))[..., None]   # soft vignette
    grain = np.random.default_rng(np.random.SeedSequence([4202, seed, size])).standard_normal(
        (size, size, 1)) * 0.008
    return np.clip(img + grain, 0, 1).astype(np.float32)


def _col(a):
    """(T,) -> (T, 1, 1) float32 for broadcasting over an image crop."""
    return np.asarray(a, np.float32).reshape(-1, 1, 1)


class _Renderer:
    """Draws one speaker at one size.  `frames(J)` renders joints (T, len(JOINTS)) as
    (T, H, W, 3) uint8, vectorised over a chunk of frames and over the pixels of each
    shape's bounding box (the union over the chunk)."""

    def __init__(self, style: dict, size: int):
        self.style = style
        self.size = size
        self.px = 2.0 / size
        self.inv_px = np.float32(size / 2.0)
        self.xs = ((2 * np.arange(size) + 1) / size - 1).astype(np.float32)
        self.bg = _background(style, size)
        ap = style["appearance"]
        self.skin = np.asarray(ap["skin"], np.float32)
        self.shirt = np.asarray(ap["shirt"], np.float32)
        self.stripe = np.asarray(ap["shirt_stripe"], np.float32)
        self.hair = np.asarray(ap["hair"], np.float32)
        self.sleeve = self.shirt * np.float32(0.9)
        self.sleeve_fore = self.sleeve if ap["long_sleeves"] else self.skin
        self.rim = self.stripe * np.float32(0.55)
        self.dark = np.array([0.10, 0.07, 0.07], np.float32)
        self.lips = np.array([0.45, 0.12, 0.12], np.float32)
        # frames per chunk: about 32 at 64 x 64, one at 256 x 256 and above
        self.chunk = int(np.clip(round(32 * (64.0 / size) ** 2), 1, 32))

    def _grid(self, x0, x1, y0, y1):
        """Crop covering the union of the boxes (arrays over frames), 2-pixel margin:
        (row slice, column slice, X (1, 1, w), Y (1, h, 1))."""
        n = self.size
        c0 = max(0, int(math.floor((float(np.min(x0)) + 1) * n / 2)) - 2)
        c1 = min(n, int(math.ceil((float(np.max(x1)) + 1) * n / 2)) + 2)
        r0 = max(0, int(math.floor((float(np.min(y0)) + 1) * n / 2)) - 2)
        r1 = min(n, int(math.ceil((float(np.max(y1)) + 1) * n / 2)) + 2)
        if c0 >= c1 or r0 >= r1:
            return None
        return (slice(r0, r1), slice(c0, c1), self.xs[None, None, c0:c1],
                self.xs[None, r0:r1, None])

    def _paint(self, img, g, d, color, shade=None):
        """Composite `color` (3,) or (T, h, w, 3), times `shade`, with the coverage of
        the signed distance d (a one-pixel linear ramp: box-filter anti-aliasing)."""
        a = np.clip(np.float32(0.5) - d * self.inv_px, 0.0, 1.0)
        reg = img[:, g[0], g[1]]
        col = color if shade is None else shade[..., None] * color
        reg += a[..., None] * (col - reg)

    def capsule(self, img, p, q, r0, r1, color):
        """Tapered capsule between points p and q, (T, 2) each, radii r0 -> r1."""
        rm = max(r0, r1)
        g = self._grid(np.minimum(p[:, 0], q[:, 0]) - rm, np.maximum(p[:, 0], q[:, 0]) + rm,
                       np.minimum(p[:, 1], q[:, 1]) - rm, np.maximum(p[:, 1], q[:, 1]) + rm)
        if g is None:
            return
        X, Y = g[2], g[3]
        px, py = _col(p[:, 0]), _col(p[:, 1])
        bx, by = _col(q[:, 0] - p[:, 0]), _col(q[:, 1] - p[:, 1])
        ax, ay = X - px, Y - py
        h = np.clip((ax * bx + ay * by) / np.maximum(bx * bx + by * by, 1e-12), 0.0, 1.0)
        dx, dy = ax - bx * h, ay - by * h
        dist = np.sqrt(dx * dx + dy * dy)
        r = np.float32(r0) + np.float32(r1 - r0) * h
        shade = 0.78 + 0.22 * np.sqrt(np.clip(1.0 - (dist / r) ** 2, 0.0, 1.0))
        self._paint(img, g, dist - r, color, shade)

    def ellipse(self, img, c, ra, rb, ang, color, cut=None, shade=True):
        """Ellipses at c (T, 2) with semi-axes ra (along the angle ang (T,)) and rb.
        `cut` = (offset, bend): keep only v < offset + bend * u^2 / ra in the ellipse's
        frame (the hair fringe)."""
        rm = max(ra, rb)
        g = self._grid(c[:, 0] - rm, c[:, 0] + rm, c[:, 1] - rm, c[:, 1] + rm)
        if g is None:
            return
        X, Y = g[2] - _col(c[:, 0]), g[3] - _col(c[:, 1])
        cs, sn = _col(np.cos(ang)), _col(np.sin(ang))
        u = X * cs + Y * sn
        v = Y * cs - X * sn
        ua, vb = u * np.float32(1.0 / ra), v * np.float32(1.0 / rb)
        k0 = np.sqrt(ua * ua + vb * vb)
        k1 = np.sqrt((ua * np.float32(1.0 / ra)) ** 2 + (vb * np.float32(1.0 / rb)) ** 2)
        d = k0 * (k0 - 1.0) / np.maximum(k1, 1e-6)
        if cut is not None:
            d = np.maximum(d, v - np.float32(cut[0]) - np.float32(cut[1] / ra) * u * u)
        sh = (0.80 + 0.20 * np.sqrt(np.clip(1.0 - k0 * k0, 0.0, 1.0))) if shade else None
        self._paint(img, g, d, color, sh)

    def torso(self, img, xc, top, w, flare):
        """Rounded trapezoid from `top` (T,) down past the frame, half width w widening
        by `flare` per unit of height, with vertical stripes that move with it."""
        rc = np.float32(0.12)
        wmax = w + flare * 2.2 + 0.1
        g = self._grid(xc - wmax, xc + wmax, top, np.full_like(top, 1.0))
        if g is None:
            return
        X, Y = g[2], g[3]
        tp = _col(top)
        wy = np.float32(w) + np.float32(flare) * (Y - tp)
        lx = X - _col(xc)
        ds = np.abs(lx) - wy + rc
        dt = (tp - Y) + rc
        d = (np.sqrt(np.maximum(ds, 0) ** 2 + np.maximum(dt, 0) ** 2)
             + np.minimum(np.maximum(ds, dt), 0) - rc)
        m = (0.5 + 0.5 * np.tanh(3.0 * np.cos(np.float32(2 * np.pi / 0.16) * lx)))[..., None]
        col = self.shirt * (1 - m) + self.stripe * m
        shade = 1.0 - 0.22 * np.clip(lx / wy, -1, 1) ** 2
        self._paint(img, g, d, col, shade)

    def skeleton(self, J):
        """Joint positions (normalised coordinates) of frames of joints (T, len(JOINTS)):
        dict of (T,) and (T, 2) arrays."""
        b = self.style["body"]
        J = np.atleast_2d(np.asarray(J, np.float64))
        xc = b["x"] + 0.5 * J[:, _J["torso_lean"]]
        sy = b["shoulder_y"] - J[:, _J["breath"]]
        hh = b["head_r"] * b["head_aspect"]
        head = np.stack([xc + J[:, _J["head_dx"]],
                         sy - b["neck_len"] - 0.85 * hh + J[:, _J["head_dy"]]], 1)
        sk = {"xc": xc, "sy": sy, "head": head, "hh": hh, "roll": J[:, _J["head_roll"]]}
        for side, s in (("r", -1.0), ("l", 1.0)):
            th = J[:, _J[side + "_shoulder"]]
            al = th + J[:, _J[side + "_elbow"]]
            wa = al + J[:, _J[side + "_wrist"]]
            sh = np.stack([xc + s * b["shoulder_w"], sy + 0.04], 1)
            el = sh + b["upper_arm"] * np.stack([s * np.sin(th), np.cos(th)], 1)
            wr = el + b["forearm"] * np.stack([s * np.sin(al), np.cos(al)], 1)
            hd = np.stack([s * np.sin(wa), np.cos(wa)], 1)
            sk[side] = (sh, el, wr, hd)
        return sk

    def points(self, J) -> np.ndarray:
        """(T, len(synth_draw.POINTS), 2) float64 pixel positions, the convention of
        version 3's `Renderer.points` (x right, y down, pixel k spanning [k, k + 1)).
        Version 2 draws no nose and no hips: the nose is the face's centre line between
        the eyes and the mouth, the hips lie on the torso 0.95 below the shoulder line at
        0.57 of its half width (version 3's proportions; often below the frame)."""
        b = self.style["body"]
        sk = self.skeleton(J)
        hh = sk["hh"]
        pts = [self._head_point(sk, 0.0, -hh), self._head_point(sk, 0.0, 0.20 * hh),
               np.stack([sk["xc"], sk["sy"]], 1)]
        for part in (0, 1, 2):                      # shoulders, elbows, wrists
            pts += [sk["r"][part], sk["l"][part]]
        pts += [sk[s][2] + 2.2 * b["hand_r"] * sk[s][3] for s in ("r", "l")]  # the hand's far end
        for s in (-1.0, 1.0):
            pts.append(np.stack([sk["xc"] + s * 0.57 * b["torso_w"], sk["sy"] + 0.95], 1))
        return (np.stack(pts, 1) + 1.0) * self.size / 2.0

    def _head_point(self, sk, lx, ly):
        """Point at (lx, ly) in the head's rotated frame, (T, 2)."""
        c, s = np.cos(sk["roll"]), np.sin(sk["roll"])
        return sk["head"] + np.stack([c * lx - s * ly, s * lx + c * ly], 1)

    def _draw(self, J):
        b = self.style["body"]
        sk = self.skeleton(J)
        T = len(sk["xc"])
        img = np.repeat(self.bg[None], T, axis=0)
        hr, hh, roll = b["head_r"], sk["hh"], sk["roll"]
        hc = sk["head"]
        hb = b["hair_back"]
        self.ellipse(img, self._head_point(sk, 0.0, -0.04 * hh + b["hair_drop"]),
                     hr * hb * 1.05, hh * hb + b["hair_drop"], roll, self.hair)
        neck_top = np.stack([hc[:, 0], hc[:, 1] + 0.6 * hh], 1)
        self.capsule(img, np.stack([sk["xc"], sk["sy"] + 0.05], 1), neck_top,
                     b["neck_r"], b["neck_r"], self.skin * np.float32(0.92))
        self.torso(img, sk["xc"], sk["sy"] - 0.02, b["torso_w"], b["torso_flare"])
        self.ellipse(img, hc, hr, hh, roll, self.skin)
        self.ellipse(img, hc, hr * 1.04, hh * 1.03, roll, self.hair, cut=(-0.38 * hh, 0.35 * hh))
        for s in (-1.0, 1.0):
            self.ellipse(img, self._head_point(sk, s * 0.38 * hr, -0.02 * hh), 0.12 * hr,
                         0.15 * hr, roll, self.dark, shade=False)
        # the mouth: one ellipse whose height follows the syllable envelope
        mo = np.asarray(J, np.float64)[:, _J["mouth"]]
        mc = self._head_point(sk, 0.0, 0.50 * hh)
        rb_max = 0.27 * hr
        ra = 0.32 * hr
        g = self._grid(mc[:, 0] - ra, mc[:, 0] + ra, mc[:, 1] - rb_max, mc[:, 1] + rb_max)
        if g is not None:
            X, Y = g[2] - _col(mc[:, 0]), g[3] - _col(mc[:, 1])
            cs, sn = _col(np.cos(roll)), _col(np.sin(roll))
            u = (X * cs + Y * sn) * np.float32(1.0 / ra)
            rb = _col((0.05 + 0.22 * mo) * hr)
            v = (Y * cs - X * sn) / rb
            k0 = np.sqrt(u * u + v * v)
            k1 = np.sqrt((u * np.float32(1.0 / ra)) ** 2 + (v / rb) ** 2)
            self._paint(img, g, k0 * (k0 - 1.0) / np.maximum(k1, 1e-6), self.lips)
        edge = 1.2 * self.px + 0.012     # a dark rim separates the sleeve from the torso
        long_sleeves = self.style["appearance"]["long_sleeves"]
        for side in ("r", "l"):
            sh, el, wr, hd = sk[side]
            self.capsule(img, sh, el, b["arm_r"] + edge, b["arm_r"] * 0.92 + edge, self.rim)
            self.capsule(img, sh, el, b["arm_r"], b["arm_r"] * 0.92, self.sleeve)
            if long_sleeves:
                self.capsule(img, el, wr, b["fore_r"] * 1.05 + edge, b["fore_r"] * 0.9 + edge,
                             self.rim)
            self.capsule(img, el, wr, b["fore_r"] * 1.05, b["fore_r"] * 0.9, self.sleeve_fore)
            self.ellipse(img, wr + 0.9 * b["hand_r"] * hd, 1.3 * b["hand_r"], 0.9 * b["hand_r"],
                         np.arctan2(hd[:, 1], hd[:, 0]), self.skin)
        return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def frames(self, J):
        """Yield (start index, uint8 frames (t, H, W, 3)) chunk by chunk."""
        J = np.asarray(J, np.float64)
        for k in range(0, len(J), self.chunk):
            yield k, self._draw(J[k:k + self.chunk])

    def frame(self, j) -> np.ndarray:
        return self._draw(np.asarray(j, np.float64)[None])[0]



# --------------------------------------------------------------------------- clips

def n_frames_for(seconds: float, fps: float) -> int:
    return int(math.ceil(seconds * fps - 1e-9))


def _as_style(speaker_style) -> dict:
    if isinstance(speaker_style, (int, np.integer)):
        return _STYLE_BY_INDEX(int(speaker_style))
    if not isinstance(speaker_style, dict):
        raise AngieInputError("speaker_style must be a style dict (see synth.SPEAKERS) or an index")
    return speaker_style


def _speaker_index(style: dict) -> int:
    """A style dict's stand-in for a speaker index (picks its base voice in version 4)."""
    return sum(ord(c) * (i + 1) for i, c in enumerate(style["name"]))


def _plan_clip(style: dict, seed: int, seconds: float, fps: float, version: int = VERSION,
               look=None, voices="train", speaker=None, voice=None):
    """Audio, joints and meta (no frames) of one clip.  Version 3 adds the joints of
    JOINTS_V3, the look and the clip's framing (meta["look"], meta["framing"]).  Version
    4 speaks sentences with a voice of the pool `voices` (speaker `speaker`'s habits;
    `voice` forces one) and detects the timeline in that clean speech before augmenting
    it (meta["voice"], meta["augmentation"])."""
    if seconds <= 0:
        raise AngieInputError(f"clip length {seconds} s must be positive")
    if fps <= 0:
        raise AngieInputError(f"fps {fps} must be positive")
    _check_version(version)
    # spawn(5)[:3] are spawn(3): version 3 keeps version 2's audio and joints of a seed
    ss_tl, ss_audio, ss_motion, ss_v3, ss_framing = np.random.SeedSequence(int(seed)).spawn(5)
    n_samples = int(round(seconds * SAMPLE_RATE))
    speech = None
    if version >= 4:
        # the same children as version 3, other uses: ss_tl draws the voice, the sentences
        # and the pauses, ss_audio the augmentation; motion, extras and framing as before
        pool = synth_speech.voice_pool(voices)
        if voice is not None:
            synth_speech.voice_pool([voice])
        habit = synth_speech.speaker_habit(style, _speaker_index(style) if speaker is None else speaker,
                                           pool)
        speech = synth_speech.speak(habit, pool, float(seconds), SAMPLE_RATE,
                                    np.random.default_rng(ss_tl), voice)
        tl, art = synth_speech.detect_timeline(speech["audio"], SAMPLE_RATE, speech["pauses"])
        ts = np.arange(n_samples) / SAMPLE_RATE
        in_speech = np.zeros(n_samples, bool)
        for a, b in tl["phrases"]:
            in_speech |= (ts >= a) & (ts < b)
        audio, aug = synth_speech.augment(speech["audio"], SAMPLE_RATE, np.random.default_rng(ss_audio),
                                          in_speech)
    else:
        tl = _timeline(style, np.random.default_rng(ss_tl), float(seconds))
        audio, art = _synth_audio(style, tl, n_samples, np.random.default_rng(ss_audio))
    T = n_frames_for(seconds, fps)
    t = np.arange(T) / float(fps)
    # articulation averaged over each frame's interval, centred on the frame time
    c = np.concatenate([[0.0], np.cumsum(art)])
    lo = np.clip(np.round((t - 0.5 / fps) * SAMPLE_RATE).astype(int), 0, n_samples)
    hi = np.clip(np.round((t + 0.5 / fps) * SAMPLE_RATE).astype(int), 0, n_samples)
    art_f = (c[hi] - c[lo]) / np.maximum(hi - lo, 1)
    aux = {}
    J, beat_info = _motion(style, tl, t, art_f, np.random.default_rng(ss_motion), aux)
    names = JOINTS
    if version >= 3:
        J = np.concatenate([J, _motion_v3(style, tl, t, beat_info, aux,
                                          np.random.default_rng(ss_v3))], 1)
        names = JOINTS_V3
    meta = {
        "format": FORMAT + "-clip", "version": int(version),
        "fps": float(fps), "n_frames": T, "seconds": float(seconds),
        "sample_rate": SAMPLE_RATE, "n_samples": n_samples, "seed": int(seed),
        "frame_times": "frame k (file %06d, k + 1) shows time k / fps",
        "beats": [b["time"] for b in beat_info],
        "beat_info": beat_info,
        "syllable_onsets": [round(s["onset"], 5) for s in tl["syllables"]],
        "phrases": [[round(a, 5), round(b, 5)] for a, b in tl["phrases"]],
        "pauses": [[round(a, 5), round(b, 5)] for a, b in tl["pauses"]],
        "joint_names": list(names),
        "joint_units": "radians, except head_dx, head_dy, breath (image half-widths) "
                       "and mouth (0 closed .. 1 open)" + (
                           "; r_shrug, l_shrug image half-widths up, r_hand_open, "
                           "l_hand_open 0 fist .. 1 spread" if version >= 3 else ""),
        "joints": J,
        "style": style,
    }
    if version >= 3:
        lk = synth_draw.get_look(look if look is not None else style.get("look", TRAIN_LOOKS[0]))
        meta["look"] = lk
        meta["look_split"] = "unseen" if lk["name"] in UNSEEN_LOOKS else (
            "train" if lk["name"] in TRAIN_LOOKS else "custom")
        meta["framing"] = synth_draw.clip_framing(lk, np.random.default_rng(ss_framing))
    if speech is not None:
        meta["voice"] = speech["voice"]
        meta["voice_split"] = speech["voice"]["split"]
        meta["voices"] = voices if isinstance(voices, str) else list(pool)
        meta["sentences"] = speech["sentences"]
        meta["sentence_spans"] = speech["spans"]
        meta["inserted_pauses"] = speech["pauses"]
        meta["augmentation"] = aug
        meta["timeline_source"] = ("detected in the clean speech (before augmentation): pauses, "
                                   "syllable nuclei of the 300-3000 Hz band, stress by prominence")
        meta["stressed_onsets"] = [round(s["onset"], 5) for s in tl["syllables"] if s["stressed"]]
    return audio, J, meta


def _renderer(style: dict, meta: dict, size: int):
    if meta["version"] == 2:
        return _Renderer(style, int(size))
    return synth_draw.Renderer(meta["look"], int(size), meta["framing"], meta["joint_names"])


def _add_points(meta: dict, r) -> None:
    """meta["joints_2d"]: (T, len(POINTS), 2) pixel positions (version 2 too, from its
    own skeleton: the pixels of version 2 are unchanged)."""
    meta["joints_2d_names"] = list(POINTS)
    meta["joints_2d_units"] = ("pixels, x right and y down from the image's top left "
                               "corner, pixel k spanning [k, k + 1); may lie outside it")
    meta["joints_2d"] = r.points(meta["joints"])


def _meta_json(meta: dict) -> dict:
    m = dict(meta)
    m["joints"] = [[round(float(x), 5) for x in row] for row in np.asarray(meta["joints"])]
    if "joints_2d" in m:
        m["joints_2d"] = np.round(np.asarray(meta["joints_2d"], np.float64), 2).tolist()
    return m


def render_clip(speaker_style, seed: int, seconds: float = 20.0, fps: float = 25,
                size: int = 128, look=None, version: int = VERSION, parts: bool = False,
                voices="train", voice=None):
    """One clip in memory: (audio float32 (n,) at 16 kHz, frames uint8 (T, H, W, 3),
    meta dict).  `speaker_style` is a dict of SPEAKERS (or an index); `look` a name of
    LOOKS (default: the style's "look"); T = ceil(seconds * fps), n = round(seconds *
    16000).  meta["joints"] is a float array (T, J) here, meta["joints_2d"] (T, 13, 2).
    With parts (version 3 and 4), a fourth item: the part label map (T, H, W) uint8 of
    synth_draw.PARTS.  Version 4: `voices` the pool (a name of VOICE_SETS or a list of
    voice names), `voice` one voice name for this clip."""
    style = _as_style(speaker_style)
    _check_size(size)
    speaker = int(speaker_style) if isinstance(speaker_style, (int, np.integer)) else None
    audio, J, meta = _plan_clip(style, seed, seconds, fps, version, look, voices, speaker, voice)
    r = _renderer(style, meta, size)
    frames = np.empty((len(J), size, size, 3), np.uint8)
    if parts and version < 3:
        raise AngieInputError("part label maps are drawn by version 3 only")
    labels = np.empty((len(J), size, size), np.uint8) if parts else None
    if parts:
        for k in range(0, len(J), r.chunk):
            frames[k:k + r.chunk], labels[k:k + r.chunk] = r.draw(J[k:k + r.chunk], parts=True)
    else:
        for k, chunk in r.frames(J):
            frames[k:k + len(chunk)] = chunk
    meta["size"] = int(size)
    _add_points(meta, r)
    return (audio, frames, meta, labels) if parts else (audio, frames, meta)


def _check_size(size):
    if int(size) != size or not 16 <= size <= 2048:
        raise AngieInputError(f"--size {size} must be an integer from 16 to 2048 "
                              "(version 3 is drawn for 64..512)")


def _check_version(version):
    if version not in VERSIONS:
        raise AngieInputError(f"--version {version} must be one of {', '.join(map(str, VERSIONS))}")


def _write_clip(job: dict) -> dict:
    """Render and write one clip; runs in a worker process."""
    import soundfile as sf
    t0 = time.time()
    style = speaker_style(job["speaker"])
    audio, J, meta = _plan_clip(style, job["seed"], job["seconds"], job["fps"],
                                job.get("version", VERSION), job.get("look"),
                                job.get("voices", "train"), job["speaker"])
    meta["size"] = job["size"]
    meta["speaker"] = job["speaker"]
    meta["clip"] = job["clip"]
    d = job["dir"]
    if os.path.isdir(d):
        shutil.rmtree(d)
    fdir = os.path.join(d, "frames")
    os.makedirs(fdir)
    r = _renderer(style, meta, job["size"])
    for k0, chunk in r.frames(J):
        for k, img in enumerate(chunk, start=k0):
            write_png(os.path.join(fdir, f"{k + 1:06d}.png"), img)
    _add_points(meta, r)
    sf.write(os.path.join(d, "audio.wav"), audio, SAMPLE_RATE, subtype="PCM_16")
    with open(os.path.join(d, "meta.json"), "w", encoding="utf-8") as f:
        json.dump(_meta_json(meta), f)
    return {"speaker": job["speaker"], "clip": job["clip"], "n_frames": meta["n_frames"],
            "seconds": job["seconds"], "n_beats": len(meta["beats"]),
            "voice": meta["voice"]["name"] if "voice" in meta else None,
            "elapsed": time.time() - t0}


def clip_lengths(minutes: float, clip_seconds: float) -> list:
    """Clips of clip_seconds that add up to `minutes`; a remainder of at least a second
    becomes a shorter last clip."""
    total = minutes * 60.0
    n = int(math.floor(total / clip_seconds + 1e-9))
    out = [float(clip_seconds)] * n
    rest = total - n * clip_seconds
    if rest >= 1.0 - 1e-9 or not out:
        out.append(round(rest, 6))
    return out


def _parser():
    p = argparse.ArgumentParser(prog="python -m core synth",
                                description="Render synthetic talking speakers whose gestures "
                                            "are caused by their audio.")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--speakers", type=int, default=2, help="number of speakers (default 2)")
    p.add_argument("--minutes", type=float, default=1.0,
                   help="minutes of footage per speaker (default 1)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--size", type=int, default=128,
                   help="frame size in pixels (default 128; 64 for the tiny preset, 256 for paper)")
    p.add_argument("--clip-seconds", type=float, default=20.0,
                   help="length of each clip in seconds (default 20)")
    p.add_argument("--fps", type=float, default=25.0, help="frame rate (default 25)")
    p.add_argument("--looks", choices=sorted(LOOK_SETS), default="train",
                   help="the looks the clips cycle through: train (default), unseen (never "
                        "used in training: the unseen-look test) or all (version 3)")
    p.add_argument("--voices", choices=sorted(VOICE_SETS), default="train",
                   help="the voices version 4 speaks with: train (default), unheard (never used "
                        "in training: other dialects, variants, languages and flite voices) or all")
    p.add_argument("--version", type=int, default=VERSION, choices=VERSIONS,
                   help=f"footage version (default {VERSION}; 2 is what the shipped tiny model "
                        "was trained on; 3 adds hands, head turn, shrugs and the looks; 4 is version 3 "
                        "speaking real synthesized speech (espeak-ng, flite), augmented, with the "
                        "gestures placed from the timeline detected in it)")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _run(args)
    except AngieInputError as e:
        print(f"synth: error: {e}", file=sys.stderr)
        return 2


def _run(args) -> int:
    if args.speakers < 1:
        raise AngieInputError(f"--speakers {args.speakers} must be at least 1")
    if not args.minutes > 0:
        raise AngieInputError(f"--minutes {args.minutes} must be positive")
    if not args.clip_seconds >= 1.0:
        raise AngieInputError(f"--clip-seconds {args.clip_seconds} must be at least 1")
    if not args.fps > 0:
        raise AngieInputError(f"--fps {args.fps} must be positive")
    _check_size(args.size)
    _check_version(args.version)
    if args.version >= 4:
        synth_speech.check_tools()
    voices = getattr(args, "voices", "train")
    out = os.path.abspath(args.out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise AngieInputError(f"cannot create output folder '{args.out}': {e.strerror}") from None
    lengths = clip_lengths(args.minutes, args.clip_seconds)
    pool = LOOK_SETS[args.looks]
    jobs = []
    for i in range(args.speakers):
        for j, sec in enumerate(lengths):
            seed = int(np.random.SeedSequence([int(args.seed) & 0xFFFFFFFF, i, j])
                       .generate_state(1)[0])
            # clip j of speaker i wears look (i + j * speakers) of the pool: every speaker
            # (a voice and gesture habit) wears every look of the pool over its clips
            look = pool[(i + j * args.speakers) % len(pool)] if args.version >= 3 else None
            jobs.append({"speaker": i, "clip": j, "seed": seed, "seconds": sec,
                         "fps": float(args.fps), "size": int(args.size),
                         "version": int(args.version), "look": look, "voices": voices,
                         "dir": os.path.join(out, f"speaker_{i}", f"clip_{j}")})
    workers = _n_workers(len(jobs))
    if args.version >= 4 and workers > 1:
        synth_speech.warm_up()
    print(f"synth: version {args.version}, {args.speakers} speaker(s) x {len(lengths)} clip(s) of "
          f"{args.clip_seconds:g} s at {args.size}x{args.size}, {args.fps:g} fps"
          f"{', ' + args.looks + ' looks' if args.version >= 3 else ''}"
          f"{', ' + voices + ' voices' if args.version >= 4 else ''} -> {out} ({workers} worker(s))",
          file=sys.stderr, flush=True)
    t0 = time.time()
    results = []

    def report(res):
        results.append(res)
        print(f"synth: speaker {res['speaker']} clip {res['clip'] + 1}/{len(lengths)} "
              f"({res['seconds']:g} s, {res['n_frames']} frames, {res['n_beats']} beats) "
              f"in {res['elapsed']:.1f} s [{len(results)}/{len(jobs)}]",
              file=sys.stderr, flush=True)

    if workers > 1:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("fork")) as ex:
            futs = [ex.submit(_write_clip, jb) for jb in jobs]
            for fu in as_completed(futs):
                report(fu.result())
    else:
        for jb in jobs:
            report(_write_clip(jb))
    voice_of = {(r["speaker"], r["clip"]): r.get("voice") for r in results}
    manifest = {
        "format": FORMAT, "version": int(args.version), "layout": "frame folders with audio.wav",
        "fps": float(args.fps), "size": int(args.size), "sample_rate": SAMPLE_RATE,
        "seed": int(args.seed), "clip_seconds": float(args.clip_seconds),
        "minutes": float(args.minutes),
        **({"looks": args.looks, "look_names": list(pool), "train_looks": list(TRAIN_LOOKS),
            "unseen_looks": list(UNSEEN_LOOKS)} if args.version >= 3 else {}),
        **({"voices": voices, "voice_names": list(VOICE_SETS[voices]),
            "train_voices": list(TRAIN_VOICES), "unheard_voices": list(UNHEARD_VOICES)}
           if args.version >= 4 else {}),
        "speakers": [{"index": i, "name": speaker_style(i)["name"], "dir": f"speaker_{i}",
                      "style": speaker_style(i)} for i in range(args.speakers)],
        "clips": [{"speaker": jb["speaker"], "clip": jb["clip"],
                   "dir": f"speaker_{jb['speaker']}/clip_{jb['clip']}",
                   "frames": f"speaker_{jb['speaker']}/clip_{jb['clip']}/frames",
                   "audio": f"speaker_{jb['speaker']}/clip_{jb['clip']}/audio.wav",
                   "meta": f"speaker_{jb['speaker']}/clip_{jb['clip']}/meta.json",
                   "seconds": jb["seconds"], "n_frames": n_frames_for(jb["seconds"], jb["fps"]),
                   "seed": jb["seed"], **({"look": jb["look"]} if jb["look"] else {}),
                   **({"voice": voice_of[jb["speaker"], jb["clip"]]} if args.version >= 4 else {})}
                  for jb in jobs],
    }
    tmp = os.path.join(out, f"manifest.json.partial-{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(manifest, f, indent=1)
    os.replace(tmp, os.path.join(out, "manifest.json"))
    n_fr = sum(r["n_frames"] for r in results)
    print(f"synth: done, {len(jobs)} clip(s), {n_fr} frames in {time.time() - t0:.1f} s",
          file=sys.stderr, flush=True)
    return 0


def _n_workers(n_jobs: int) -> int:
    env = os.environ.get("ANGIE_SYNTH_WORKERS")
    if env:
        try:
            w = int(env)
        except ValueError:
            raise AngieInputError(f"ANGIE_SYNTH_WORKERS='{env}' must be an integer") from None
    else:
        w = min(2, os.cpu_count() or 1)
    if not hasattr(os, "fork"):
        w = 1
    return max(1, min(w, n_jobs))


if __name__ == "__main__":
    sys.exit(main())
