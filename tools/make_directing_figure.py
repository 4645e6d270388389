"""docs/directing.png: what directing a gesture looks like (README, "Directing the motion").

The sample model on 2.6 s of the sample speech: the frame at 1.2 s with the live
overlay's rules (the selected region white and thicker, a hidden region left out), before
and after an edit that moves region 2 eight pixels right over frames 40-60 (rendered with
`python -m core render --keep-from`, as Render Edited Motion does), and region 2's x curve
over the frames as the Graph Editor shows it (generated grey, edited orange).  Run with
the core environment: .venv-core/bin/python tools/make_directing_figure.py
"""
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from core.images import read_picture  # noqa: E402
from core.overlay import default_palette, draw_regions  # noqa: E402
from core.regions_file import read_regions  # noqa: E402
from core.writer import write_png  # noqa: E402

REGION, HIDDEN, FRAME, SCALE = 2, 6, 50, 4
MODEL = os.path.join(ROOT, "samples", "models", "angie-small.safetensors")
IMAGE = os.path.join(ROOT, "samples", "speaker.png")


def core(*args):
    subprocess.run([sys.executable, "-m", "core", *map(str, args)], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL)


def panel(job, n):
    """Frame n upscaled, the regions drawn over it by the live overlay's rules."""
    data = read_regions(os.path.join(job, "regions.json"))
    img = read_picture(os.path.join(job, "frames", f"frame_{n:06d}.png")) / 255.0
    big = np.repeat(np.repeat(img, SCALE, 0), SCALE, 1)
    fr = data["frames"][n - 1]
    mu = np.asarray(fr["mu"]) * SCALE
    cov = np.asarray(fr["cov"]) * SCALE * SCALE
    cols = default_palette(len(mu)).astype(np.float64)
    cols[REGION] = (1.0, 1.0, 1.0, 1.0)
    keep = [k for k in range(len(mu)) if k != HIDDEN]
    thin = draw_regions(mu[keep], cov[keep], big.shape[1], big.shape[0], cols[keep], line_width=2.0)
    thick = draw_regions(mu[[REGION]], cov[[REGION]], big.shape[1], big.shape[0], cols[[REGION]],
                         line_width=5.0)
    out = big.astype(np.float64)
    for layer in (thin, thick):
        a = layer[..., 3:4]
        out = out * (1 - a) + layer[..., :3] * a
    return out


def curve_panel(gen, edit, h):
    """Region x over the frames, as a graph: grey the generated keys, orange the edited."""
    w = 2 * h
    out = np.full((h, w, 3), 0.16)
    lo, hi = min(gen + edit) - 2, max(gen + edit) + 2
    for x in range(0, w, w // 13):
        out[:, x] = 0.22
    for vals, col in ((gen, (0.6, 0.6, 0.6)), (edit, (1.0, 0.55, 0.1))):
        xs = np.linspace(4, w - 5, len(vals))
        ys = (h - 5) - (np.asarray(vals) - lo) / (hi - lo) * (h - 10)
        for i in range(len(vals) - 1):
            for t in np.linspace(0, 1, 24):
                x, y = xs[i] + t * (xs[i + 1] - xs[i]), ys[i] + t * (ys[i + 1] - ys[i])
                out[int(y) - 1:int(y) + 2, int(x) - 1:int(x) + 2] = col
    return out


def main():
    with tempfile.TemporaryDirectory() as tmp:
        wav = os.path.join(tmp, "speech.wav")
        import soundfile as sf
        audio, sr = sf.read(os.path.join(ROOT, "samples", "speech.wav"))
        sf.write(wav, audio[: int(2.6 * sr)], sr)
        job = os.path.join(tmp, "job")
        core("infer", "--audio", wav, "--image", IMAGE, "--model", MODEL, "--out", job, "--fps", 25,
             "--precision", "fp32")
        before = panel(job, FRAME)
        data = read_regions(os.path.join(job, "regions.json"))
        gen = [fr["mu"][REGION][0] for fr in data["frames"]]
        for i in range(39, 60):                      # frames 40-60: region 2 eight pixels right
            data["frames"][i]["mu"][REGION][0] += 8.0
            data["frames"][i].pop("z", None)
        edited = os.path.join(tmp, "edited.json")
        with open(edited, "w") as f:
            json.dump(data, f)
        core("render", "--motion", edited, "--image", IMAGE, "--model", MODEL, "--out", job,
             "--keep-from", job, "--precision", "fp32")
        after = panel(job, FRAME)
        edit = [fr["mu"][REGION][0] for fr in read_regions(os.path.join(job, "regions.json"))["frames"]]
        h = before.shape[0]
        gap = np.full((h, 6, 3), 1.0)
        fig = np.concatenate([before, gap, after, gap, curve_panel(gen, edit, h)], 1)
        out = os.path.join(ROOT, "docs", "directing.png")
        write_png(out, (np.clip(fig, 0, 1) * 255 + 0.5).astype(np.uint8))
        print(out, os.path.getsize(out), "bytes")


if __name__ == "__main__":
    main()
