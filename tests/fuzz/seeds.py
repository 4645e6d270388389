"""Seed corpora of the fuzz targets, generated at run time (no binary corpus in git).

A fuzz input is one selector byte (which file suffix the harness gives the bytes, or
which checkpoint mode it runs) followed by the file's content.  `write_seeds(target,
folder)` writes a few valid files of each format in that framing:

* audio: WAV 8/16/24-bit, float, 8 and 48 kHz, stereo; FLAC; OGG; MP3 (0.3 s each);
* image: PNG (RGB, grey, RGBA, 16-bit), JPEG, EXR (half, RGBA), TIFF (48 x 40);
* checkpoint: a small valid ANGIE safetensors file (tiny config, three tensors), its
  truncation, a pickle, and its header alone for the header-mutation mode.
"""
from __future__ import annotations

import io
import os
import struct
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
for _p in (ROOT, os.path.join(ROOT, "tests")):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from helpers import write_image  # noqa: E402

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3")
IMAGE_SUFFIXES = (".png", ".jpg", ".exr", ".tif")
CKPT_SUFFIXES = (".safetensors", ".safetensors", ".bin", ".pt")
CKPT_MODES = ("file", "header")           # raw file bytes | header JSON on valid data


def pick(seq, data: bytes):
    """(item chosen by the first byte, the rest)."""
    if not data:
        return seq[0], b""
    return seq[data[0] % len(seq)], data[1:]


def _framed(index: int, content: bytes) -> bytes:
    return bytes([index]) + content


def audio_seeds() -> dict:
    import numpy as np
    import soundfile as sf
    out = {}

    def sig(sr, seconds=0.3):
        t = np.arange(int(sr * seconds)) / sr
        return (0.3 * np.sin(2 * np.pi * 220 * t) * np.clip(np.sin(2 * np.pi * 5 * t), 0, None)).astype(np.float32)

    def enc(data, sr, fmt, subtype=None):
        b = io.BytesIO()
        sf.write(b, data, sr, format=fmt, subtype=subtype)
        return b.getvalue()
    s = AUDIO_SUFFIXES.index
    out["wav16"] = _framed(s(".wav"), enc(sig(16000), 16000, "WAV", "PCM_16"))
    out["wav8k_u8"] = _framed(s(".wav"), enc(sig(8000), 8000, "WAV", "PCM_U8"))
    out["wav24_48k"] = _framed(s(".wav"), enc(sig(48000), 48000, "WAV", "PCM_24"))
    out["wav_float_stereo"] = _framed(s(".wav"), enc(np.stack([sig(22050)] * 2, 1), 22050, "WAV", "FLOAT"))
    out["wav_silence"] = _framed(s(".wav"), enc(np.zeros(1600, np.float32), 16000, "WAV", "PCM_16"))
    out["flac"] = _framed(s(".flac"), enc(sig(16000), 16000, "FLAC"))
    out["ogg"] = _framed(s(".ogg"), enc(sig(16000), 16000, "OGG", "VORBIS"))
    out["mp3"] = _framed(s(".mp3"), enc(sig(16000), 16000, "MP3", "MPEG_LAYER_III"))
    return out


def image_seeds() -> dict:
    import numpy as np
    import tempfile
    out = {}
    yy, xx = np.mgrid[0:40, 0:48]
    rgb = np.stack([xx / 48.0, yy / 40.0, 0.5 + 0.5 * np.sin(xx / 5.0)], -1)

    def enc(suffix, arr, fmt):
        arr = np.ascontiguousarray(arr if arr.ndim == 3 else arr[:, :, None])
        with tempfile.TemporaryDirectory() as d:
            p = os.path.join(d, "seed" + suffix)
            write_image(p, arr, fmt)
            with open(p, "rb") as f:
                return f.read()
    s = IMAGE_SUFFIXES.index
    u8 = (rgb * 255).astype(np.uint8)
    out["png_rgb"] = _framed(s(".png"), enc(".png", u8, "uint8"))
    out["png_grey"] = _framed(s(".png"), enc(".png", u8[:, :, 0], "uint8"))
    out["png_rgba"] = _framed(s(".png"), enc(".png", np.dstack([u8, u8[:, :, :1]]), "uint8"))
    out["png_16"] = _framed(s(".png"), enc(".png", (rgb * 65535).astype(np.uint16), "uint16"))
    out["jpg"] = _framed(s(".jpg"), enc(".jpg", u8, "uint8"))
    out["exr_rgba"] = _framed(s(".exr"), enc(".exr", np.dstack([rgb, np.ones((40, 48))]).astype(np.float32),
                                             "half"))
    out["tif_16"] = _framed(s(".tif"), enc(".tif", (rgb * 65535).astype(np.uint16), "uint16"))
    out["tif_float"] = _framed(s(".tif"), enc(".tif", rgb.astype(np.float32), "float"))
    return out


def small_checkpoint() -> bytes:
    """A valid ANGIE model file (tiny config) holding three small tensors."""
    import tempfile

    import torch

    from core.checkpoint import save_checkpoint
    from core.config import tiny
    g = torch.Generator().manual_seed(0)
    tensors = {"region_predictor.regions.bias": torch.randn(10, generator=g),
               "vq.mu.codebook": torch.randn(4, 3, generator=g).half(),
               "gpt.pos": torch.arange(6, dtype=torch.int64)}
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "small.safetensors")
        save_checkpoint(p, tiny(), tensors, ["motion", "vq", "gpt"])
        with open(p, "rb") as f:
            return f.read()


def split_checkpoint(data: bytes) -> tuple[bytes, bytes]:
    """(header JSON bytes, tensor data bytes) of a safetensors file."""
    (n,) = struct.unpack("<Q", data[:8])
    return data[8:8 + n], data[8 + n:]


def checkpoint_seeds() -> dict:
    import pickle
    ck = small_checkpoint()
    header, _ = split_checkpoint(ck)
    file_mode, header_mode = CKPT_MODES.index("file"), CKPT_MODES.index("header")
    # the second byte picks the suffix in "file" mode
    st = CKPT_SUFFIXES.index(".safetensors")
    return {
        "valid": bytes([file_mode, st]) + ck,
        "truncated": bytes([file_mode, st]) + ck[:len(ck) - 7],
        "pickle": bytes([file_mode, st]) + pickle.dumps({"w": [1.0, 2.0]}, protocol=2),
        "pt": bytes([file_mode, CKPT_SUFFIXES.index(".pt")]) + ck,
        "header": bytes([header_mode]) + header,
    }


SEEDS = {"audio": audio_seeds, "image": image_seeds, "checkpoint": checkpoint_seeds}


def write_seeds(target: str, folder: str) -> list[str]:
    os.makedirs(folder, exist_ok=True)
    paths = []
    for name, data in SEEDS[target]().items():
        p = os.path.join(folder, f"seed-{name}")
        with open(p, "wb") as f:
            f.write(data)
        paths.append(p)
    return paths
