"""Shared fixtures of the core tests: real files on disk, a random tiny model."""
import os
import pickle

import numpy as np
import pytest

from helpers import prepared_synth, speechlike, write_image, write_wav

os.environ.setdefault("OMP_NUM_THREADS", "2")
# idle OpenMP threads sleep instead of spinning (as the worker does, see core/cli.py): on a
# machine busy with other work, spinning threads make torch several times slower
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# the provenance metadata of every frame carries the job's time; a fixed one keeps the
# tests that compare the bytes of two runs meaningful (core/provenance.py reads it)
os.environ.setdefault("SOURCE_DATE_EPOCH", "1700000000")


@pytest.fixture(scope="session")
def speech_wav(tmp_path_factory):
    return write_wav(tmp_path_factory.mktemp("audio") / "speech.wav", speechlike(2.2))


@pytest.fixture(scope="session")
def speaker_png(tmp_path_factory):
    h, w = 80, 100
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx / w, yy / h, 0.5 + 0.5 * np.sin(xx / 7.0) * np.cos(yy / 5.0)], -1)
    img[(xx - 50) ** 2 + (yy - 30) ** 2 < 150] = (0.9, 0.7, 0.6)
    return write_image(tmp_path_factory.mktemp("image") / "speaker.png", (img * 255).astype(np.uint8))


@pytest.fixture(scope="session")
def synth_data(tmp_path_factory):
    """(src, data, cfg_path) of a prepared mini synthetic dataset (helpers.prepared_synth)."""
    return prepared_synth(tmp_path_factory)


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
