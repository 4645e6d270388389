"""What the core, Blender and fuzz tests share: real media writers (WAV, images), a
folder digest and a `python -m core` runner.  Imported as `helpers` (tests/pytest.ini
puts tests/ on the path)."""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import wave

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
#: the shipped sample model (tools/make_sample_model.py; addon/env.py SAMPLE_MODEL_REL)
SAMPLE_PRESET = "small"
SAMPLE_MODEL = os.path.join(ROOT, "samples", "models", f"angie-{SAMPLE_PRESET}.safetensors")


def speechlike(seconds, sr=16000, seed=0):
    """Syllable-rate amplitude-modulated harmonics with pauses: enough to give onsets."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * sr)) / sr
    f0 = 140 + 30 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / sr
    voiced = sum(np.sin(k * phase) / k for k in range(1, 6))
    env = np.clip(np.sin(2 * np.pi * 4.5 * t), 0, None) ** 2
    env *= (np.sin(2 * np.pi * 0.35 * t) > -0.6)
    return (0.3 * voiced * env + 0.01 * rng.standard_normal(t.size)).astype(np.float32)


def write_wav(path, signal, sr=16000) -> str:
    """A mono 16-bit WAV of `signal` (float in [-1, 1])."""
    pcm = (np.clip(signal, -1, 1) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(pcm.tobytes())
    return str(path)


def write_image(path, arr, fmt="uint8", attrs=None) -> str:
    """Any array (H, W[, C]) as an image file of the path's format, through OpenImageIO."""
    import OpenImageIO as oiio
    arr = np.ascontiguousarray(arr if np.ndim(arr) == 3 else np.asarray(arr)[:, :, None])
    h, w, c = arr.shape                          # OIIO's binding crashes on some wide 2-D arrays
    spec = oiio.ImageSpec(w, h, c, fmt)
    for k, v in (attrs or {}).items():
        spec.attribute(k, v)
    out = oiio.ImageOutput.create(str(path))
    assert out is not None, oiio.geterror()
    assert out.open(str(path), spec), out.geterror()
    assert out.write_image(arr), out.geterror()
    out.close()
    return str(path)


def speaker_picture(size=96) -> np.ndarray:
    """A figure on a light background, (size, size, 3) uint8."""
    img = np.full((size, size, 3), 230, np.uint8)
    yy, xx = np.mgrid[0:size, 0:size]
    c = size / 2
    img[((xx - c) ** 2 + (yy - size * 0.3) ** 2) < (size * 0.12) ** 2] = (200, 150, 120)
    img[(abs(xx - c) < size * 0.2) & (yy > size * 0.45)] = (40, 60, 140)
    return img


def tree_digest(folder) -> dict:
    """{relative path: sha256} of every file under folder."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def run_core(args, python=None, timeout=600, **kw) -> subprocess.CompletedProcess:
    """`python -m core ARGS` in a subprocess from the repository root, text output captured."""
    env = dict(os.environ)
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    env.update(kw.pop("env", {}) or {})
    return subprocess.run([python or sys.executable, "-m", "core", *map(str, args)], cwd=kw.pop("cwd", ROOT),
                          env=env, capture_output=True, text=True, timeout=timeout, **kw)


# --------------------------------------------------------------------------- a mini dataset
# a config smaller than `tiny`: 32 px, clips of 32 frames every 16 (4 codes per clip)
MINI = {
    "name": "test-mini", "image_size": 32, "clip_frames": 32, "clip_stride": 16,
    "region": {"num_regions": 4, "block_expansion": 8, "max_features": 32, "num_blocks": 3,
               "scale_factor": 0.5},
    "flow": {"block_expansion": 8, "max_features": 32, "num_blocks": 3, "scale_factor": 0.5},
    "generator": {"block_expansion": 8, "max_features": 32, "num_bottleneck_blocks": 1},
    "vq": {"codebook_size": 16, "code_dim": 16, "hidden": 16},
    "gpt": {"n_layer": 1, "n_embd": 32, "n_head": 2, "block_size": 4, "dropout": 0.1},
    "refine": {"conv_channels": [4, 4, 8, 8, 8], "fc_dims": [32, 16, 16], "lstm_hidden": 8},
}
SYNTH_SECONDS = 3.0            # 75 frames at 25 fps: 3 clips of 32 every 16
_CACHE = {}


def mini_cfg():
    from core.config import ModelConfig
    return ModelConfig.from_dict(MINI)


def write_config(folder) -> str:
    path = os.path.join(str(folder), "mini.json")
    if not os.path.exists(path):
        with open(path, "w") as f:
            f.write(mini_cfg().to_json())
    return path


def synth_folders(root, speakers=2, clips=2, seconds=SYNTH_SECONDS, size=32):
    """DIR/speaker_<i>/clip_<j>/frames/*.png + audio.wav + meta.json, rendered in-process."""
    import soundfile as sf

    from core.lab import synth
    for i in range(speakers):
        for j in range(clips):
            audio, frames, meta = synth.render_clip(synth.speaker_style(i), seed=100 * i + j,
                                                    seconds=seconds, fps=25, size=size)
            d = os.path.join(root, f"speaker_{i}", f"clip_{j}")
            os.makedirs(os.path.join(d, "frames"))
            for k, img in enumerate(frames):
                write_image(os.path.join(d, "frames", f"{k + 1:06d}.png"), img)
            sf.write(os.path.join(d, "audio.wav"), audio, 16000, subtype="PCM_16")
            with open(os.path.join(d, "meta.json"), "w") as f:
                json.dump({"fps": 25.0, "n_frames": int(len(frames))}, f)
    return root


def prepared_synth(tmp_path_factory):
    """(src, data, cfg_path) of a prepared mini synthetic dataset, made once per session."""
    if "synth" not in _CACHE:
        base = tmp_path_factory.mktemp("synthdata")
        src = synth_folders(str(base / "src"))
        cfg_path = write_config(base)
        data = str(base / "data")
        from core.training.data import prepare
        prepare(src, data, mini_cfg(), progress=False)
        _CACHE["synth"] = (src, data, cfg_path)
    return _CACHE["synth"]


# --------------------------------------------------------------------------- footage
def write_video(path, frames, fps=25, audio=None, sr=16000) -> str:
    """uint8 frames (T, H, W, 3) (H, W even) as an mp4 (MPEG-4 part 2) with, when `audio`
    (float mono at `sr`) is given, an AAC sound track, encoded with PyAV."""
    import av
    frames = np.asarray(frames)
    c = av.open(str(path), "w")
    vs = c.add_stream("mpeg4", rate=int(fps))
    vs.width, vs.height, vs.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
    vs.bit_rate = 2_000_000
    ast = c.add_stream("aac", rate=sr, layout="mono") if audio is not None else None
    for img in frames:
        for p in vs.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")):
            c.mux(p)
    for p in vs.encode():
        c.mux(p)
    if ast is not None:
        audio = np.asarray(audio, np.float32)
        for k in range(0, len(audio), 1024):
            af = av.AudioFrame.from_ndarray(audio[k:k + 1024][None], format="fltp", layout="mono")
            af.sample_rate = sr
            af.pts = k
            for p in ast.encode(af):
                c.mux(p)
        for p in ast.encode():
            c.mux(p)
    c.close()
    return str(path)


def write_speaker_mp4(path, seconds=4.0, seed=0, style=0, size=32, sound=True) -> str:
    """The synthetic speaker (core.lab.synth) as footage: an mp4 of its frames with its
    speech as the sound track (or none with sound=False)."""
    from core.lab import synth
    audio, frames, _ = synth.render_clip(synth.speaker_style(style), seed=seed, seconds=seconds,
                                         fps=25, size=size)
    return write_video(path, frames, 25, audio if sound else None, 16000)


def write_speaker_video(path, seconds=6.0, size=64, audio=True, speaker=0, seed=1, python=None) -> str:
    """write_speaker_mp4 in a subprocess of `python` (torch, PyAV), for the Blender-side
    tests, whose Python has neither."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join((ROOT, os.path.join(ROOT, "tests"), env.get("PYTHONPATH", "")))
    code = ("import sys, helpers; helpers.write_speaker_mp4(sys.argv[1], float(sys.argv[2]), "
            "int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), sys.argv[6] == '1')")
    proc = subprocess.run([python or sys.executable, "-c", code, str(path), str(seconds), str(seed),
                           str(speaker), str(size), "1" if audio else "0"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError(f"writing {path} failed: {proc.stderr[-2000:]}")
    return str(path)
