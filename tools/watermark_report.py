"""Measure the watermark: visual cost, speed, robustness, false positives (README "Provenance").

    .venv-core/bin/python tools/watermark_report.py --marked-set 64=DIR64 --marked-set 256=DIR256 \\
        --unmarked DIR [--unmarked DIR ...] --noise 100 --speaker-crops 100

Each --marked-set names the frames/ of a job run with --no-watermark (the unmarked
frames); the script marks them with core.watermark through the real SequenceWriter
(PNG, EXR half), applies every attack, and detects each frame on its own; "sequence"
is the detection over all frames of the set together.  --unmarked folders (synthetic
footage, any frames not generated) plus noise images and crops of the sample speaker
are the false-positive set.  Prints a markdown table.
"""
from __future__ import annotations

import argparse
import glob
import io
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from core import watermark as wm  # noqa: E402
from core.verify import read_frame  # noqa: E402
from core.writer import SequenceWriter  # noqa: E402

HASH = 0x5EED1234
#: the add-on's preview: operators/cli.py render_movie, constant_rate_factor "HIGH"
#: (Blender's CRF 20), Blender's default preset ("GOOD" = x264 medium), yuv420p
CRF = 20


def frames_of(folder: str, n: int) -> list[np.ndarray]:
    files = sorted(glob.glob(os.path.join(folder, "**", "*.png"), recursive=True))[:n]
    return [read_frame(f)[..., :3] for f in files]


def h264(frames: list[np.ndarray]) -> list[np.ndarray]:
    import av
    buf = io.BytesIO()
    h, w = frames[0].shape[:2]
    with av.open(buf, "w", format="mp4") as c:
        s = c.add_stream("libx264", rate=25)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.options = {"crf": str(CRF), "preset": "medium"}
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    buf.seek(0)
    with av.open(buf) as c:
        return [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]


def u8(a):
    return np.rint(np.clip(a, 0, 1) * 255).astype(np.uint8)


def down50(a8):
    h, w = (a8.shape[0] // 2) * 2, (a8.shape[1] // 2) * 2
    x = a8[:h, :w].astype(np.float32).reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))
    return np.rint(x).astype(np.uint8)


def crop10(a8):
    h, w = a8.shape[:2]
    cy, cx = int(round(0.1 * h)), int(round(0.1 * w))
    return a8[cy:h - cy, cx:w - cx]


def bc(a8):
    return u8((a8 / 255.0 - 0.5) * 1.2 + 0.5 - 0.05)      # contrast +20 %, brightness -5 %


def rates(imgs) -> tuple[float, float, bool]:
    d = wm.Detector()
    per = [d.add(x) for x in imgs]
    agg = d.result()
    found = np.mean([p.found for p in per])
    payload = np.mean([p.found and p.job_hash == HASH for p in per])
    return float(found), float(payload), bool(agg.found and agg.job_hash == HASH)


def measure_set(label: str, folder: str, n: int) -> list[str]:
    clean = frames_of(folder, n)
    E = wm.Embedder(HASH)
    t = time.perf_counter()
    for a in clean:
        E.apply(a)
    embed_ms = (time.perf_counter() - t) / len(clean) * 1e3
    tmp = tempfile.mkdtemp(prefix="wm-report-")
    pw = SequenceWriter(os.path.join(tmp, "png"), "png", watermark=E)
    ew = SequenceWriter(os.path.join(tmp, "exr"), "exr", watermark=E)
    png, exr, psnr = [], [], []
    for i, a in enumerate(clean, 1):
        m = read_frame(pw.write(i, a))
        png.append(u8(m))
        psnr.append(10 * np.log10(255.0 ** 2 / max(np.mean((png[-1].astype(float) - u8(a)) ** 2), 1e-12)))
        exr.append(read_frame(ew.write(i, a)))
    t = time.perf_counter()
    wm.detect(png[0])
    detect_ms = (time.perf_counter() - t) * 1e3
    h, w = clean[0].shape[:2]
    attacks = {"PNG": png, "EXR half": exr, f"H.264 CRF {CRF}": h264(png),
               "downscale 50 %": [down50(x) for x in png], "crop 10 % per side": [crop10(x) for x in png],
               "brightness -5 %, contrast +20 %": [bc(x) for x in png]}
    rows = [f"| {label} ({w} x {h}, {len(clean)} frames) | PSNR {np.mean(psnr):.1f} dB (min {np.min(psnr):.1f}); "
            f"embed {embed_ms:.2f} ms/frame; detect {detect_ms:.1f} ms/frame | | |"]
    for name, imgs in attacks.items():
        f, p, s = rates(imgs)
        rows.append(f"| {label}: {name} | {100 * f:.1f} % | {100 * p:.1f} % | {'yes' if s else 'no'} |")
    return rows


def unmarked_set(folders, n_noise: int, n_crops: int, per_folder: int) -> dict[str, list[np.ndarray]]:
    sets = {}
    for f in folders:
        sets[f"frames of {os.path.relpath(os.path.normpath(f), os.path.dirname(os.path.dirname(f)))}"] = \
            frames_of(f, per_folder)
    rng = np.random.default_rng(0)
    noise = []
    for i in range(n_noise):
        s = (64, 128, 256)[i % 3]
        x = rng.random((s, s, 3))
        if i % 2:                                   # smooth noise too, not only white
            x = wm._box(x.mean(axis=2).astype(np.float32), 5)[..., None].repeat(3, 2) + 0.1 * x
        noise.append(u8(x))
    sets["noise (white and smooth)"] = noise
    from core.verify import read_frame as rf
    sp = rf(os.path.join(ROOT, "samples", "speaker.png"))[..., :3]
    crops = []
    for _ in range(n_crops):
        h, w = sp.shape[:2]
        ch, cw = rng.integers(h // 2, h + 1), rng.integers(w // 2, w + 1)
        y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
        crops.append(u8(sp[y:y + ch, x:x + cw]))
    sets["crops of samples/speaker.png"] = crops
    return sets


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--marked-set", action="append", default=[], help="LABEL=FOLDER of unmarked generated frames")
    p.add_argument("--frames", type=int, default=250)
    p.add_argument("--unmarked", action="append", default=[], help="folder of frames that were not generated")
    p.add_argument("--per-folder", type=int, default=400)
    p.add_argument("--noise", type=int, default=100)
    p.add_argument("--speaker-crops", type=int, default=100)
    a = p.parse_args(argv)
    print("| set: attack | frames detected | payload exact | whole sequence (payload exact) |")
    print("|---|---|---|---|")
    for spec in a.marked_set:
        label, folder = spec.split("=", 1)
        for row in measure_set(label, folder, a.frames):
            print(row, flush=True)
    sets = unmarked_set(a.unmarked, a.noise, a.speaker_crops, a.per_folder)
    total = found = 0
    zmax = 0.0
    print("\n| unmarked set | frames | false positives | highest sync z |\n|---|---|---|---|")
    for name, imgs in sets.items():
        ds = [wm.detect(x) for x in imgs]
        k = sum(d.found for d in ds)
        z = max(d.sync_z for d in ds)
        total, found, zmax = total + len(ds), found + k, max(zmax, z)
        print(f"| {name} | {len(ds)} | {k} | {z:.1f} |", flush=True)
    print(f"| all | {total} | {found} | {zmax:.1f} |")
    print(f"\nthreshold sync z >= {wm.SYNC_Z:g} and tag within {wm.TAG_ERRORS} bits: theoretical false-positive "
          f"rate {wm.false_positive_rate(wm.SYNC_Z):.1e} per frame")
    return 0


if __name__ == "__main__":
    sys.exit(main())
