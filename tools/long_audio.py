"""Long-audio measurements for the README (not a test): time and peak RSS of the motion
path, and the resident size of the rendering path, for speech of a given length.

    .venv-core/bin/python tools/long_audio.py motion --seconds 3600
    .venv-core/bin/python tools/long_audio.py render --seconds 600 [--frames N]

Each run is one fresh process (peak RSS is per process).  The speech is the tests'
speech-like signal written minute by minute to a temporary WAV (16 kHz, 16-bit).
`motion`: load + features, GPT + VQ + refinement, resampling to 25 fps.  `render`: the
same, then `stream_frames` of the first N frames (default all) with the RSS sampled
every 50 ms while it runs.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import threading
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def write_speech(path: str, seconds: float, sr: int = 16000) -> str:
    import numpy as np
    import soundfile as sf
    from helpers import speechlike
    with sf.SoundFile(path, "w", sr, 1, "PCM_16") as f:
        left = seconds
        i = 0
        while left > 0:
            n = min(60.0, left)
            f.write(np.clip(speechlike(n, sr, seed=i), -1, 1))
            left -= n
            i += 1
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("motion", "render"))
    ap.add_argument("--seconds", type=float, required=True)
    ap.add_argument("--frames", type=int, default=None, help="render: only the first N frames")
    ap.add_argument("--model", default=os.path.join(ROOT, "samples", "models", "angie-small.safetensors"))
    ap.add_argument("--image", default=os.path.join(ROOT, "samples", "speaker.png"))
    a = ap.parse_args(argv)

    tmp = tempfile.mkdtemp(prefix="angie-long-")
    wav = write_speech(os.path.join(tmp, "speech.wav"), a.seconds)
    import torch

    from core.images import load_reference
    from core.infer import prepare_audio
    from core.models.angie import load_model
    from core.motion import predict_motion, resample_motion
    from core.options import GenerateOptions
    from core.render import FrameRenderer, stream_frames
    from core.runtime import release_memory, setup_worker
    setup_worker()
    opts = GenerateOptions(device="cpu", max_seconds=2 * 3600.0)
    out = {"seconds_of_audio": a.seconds, "threads": torch.get_num_threads()}
    model = load_model(a.model)
    source, _ = load_reference(a.image, model.cfg.image_size)
    renderer = FrameRenderer(model, source)
    out["rss_before_mb"] = round(rss_mb(), 1)
    t0 = time.monotonic()
    n_out, mfcc, onset = prepare_audio(wav, model.cfg, opts)
    t1 = time.monotonic()
    out["peak_rss_features_mb"] = round(peak_mb(), 1)
    motion = predict_motion(model, mfcc, onset, renderer.mu0, renderer.Lp0, opts)
    del mfcc, onset
    mu, Lp = resample_motion(motion, n_out, opts.fps)
    del motion
    release_memory()
    t2 = time.monotonic()
    out.update(frames=n_out, features_s=round(t1 - t0, 1), motion_s=round(t2 - t1, 1),
               peak_rss_motion_mb=round(peak_mb(), 1), rss_after_motion_mb=round(rss_mb(), 1))
    if a.what == "render":
        n = min(n_out, a.frames or n_out)
        top = [rss_mb()]
        stop = threading.Event()

        def sample():
            while not stop.wait(0.05):
                top[0] = max(top[0], rss_mb())
        th = threading.Thread(target=sample, daemon=True)
        th.start()
        t3 = time.monotonic()
        stream_frames(os.path.join(tmp, "job"), renderer, mu[:n], Lp[:n], opts)
        stop.set()
        th.join()
        out.update(rendered=n, render_s=round(time.monotonic() - t3, 1),
                   rss_render_max_mb=round(top[0], 1))
    import shutil
    shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
