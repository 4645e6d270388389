"""Shared fixtures of the core tests: real files on disk, a random tiny model."""
import hashlib
import os
import pickle
import wave

import numpy as np
import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")
# idle OpenMP threads sleep instead of spinning (as the worker does, see core/cli.py): on a
# machine busy with other work, spinning threads make torch several times slower
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# the provenance metadata of every frame carries the job's time; a fixed one keeps the
# tests that compare the bytes of two runs meaningful (core/provenance.py reads it)
os.environ.setdefault("SOURCE_DATE_EPOCH", "1700000000")


def write_wav(path, signal, sr=16000):
    pcm = (np.clip(signal, -1, 1) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(sr)
        w.writeframes(pcm.tobytes())
    return str(path)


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


@pytest.fixture(scope="session")
def speech_wav(tmp_path_factory):
    return write_wav(tmp_path_factory.mktemp("audio") / "speech.wav", speechlike(2.2))


@pytest.fixture(scope="session")
def speaker_png(tmp_path_factory):
    import OpenImageIO as oiio
    h, w = 80, 100
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 7.0) * np.cos(yy / 5.0)], -1)
    img[(xx - 50) ** 2 + (yy - 30) ** 2 < 150] = (0.9, 0.7, 0.6)
    path = str(tmp_path_factory.mktemp("image") / "speaker.png")
    out = oiio.ImageOutput.create(path)
    out.open(path, oiio.ImageSpec(w, h, 3, oiio.UINT8))
    out.write_image((img * 255).astype(np.uint8))
    out.close()
    return path


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    import torch

    from core.config import tiny
    from core.models.angie import Angie, save_model
    torch.manual_seed(0)
    path = str(tmp_path_factory.mktemp("model") / "tiny.safetensors")
    save_model(Angie(tiny()), path)
    return path


@pytest.fixture
def one_thread():
    """Tiny networks: with 2 intra-op threads on a busy machine every small op waits for
    the other thread, ten times slower than one thread."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tree_digest(folder) -> dict:
    """{relative path: sha256} of every file under folder."""
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            p = os.path.join(root, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, folder)] = hashlib.sha256(fh.read()).hexdigest()
    return out


@pytest.fixture
def no_unpickling(monkeypatch):
    """Any attempt to unpickle (torch.load, pickle.load/loads/Unpickler) fails the test."""
    import torch

    def boom(*a, **k):
        raise AssertionError("something tried to unpickle")
    monkeypatch.setattr(torch, "load", boom)
    monkeypatch.setattr(pickle, "load", boom)
    monkeypatch.setattr(pickle, "loads", boom)
    monkeypatch.setattr(pickle, "Unpickler", boom)
