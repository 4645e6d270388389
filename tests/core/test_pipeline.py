"""End to end: a randomly initialised tiny model from a real audio file to written frames."""
import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from core.pipeline import (GenerateOptions, Motion, audio_frames_needed, parse_fps,
                           resample_motion, run_job)
from core.errors import AngieInputError

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _digest(folder):
    h = hashlib.sha256()
    for name in sorted(os.listdir(folder)):
        with open(os.path.join(folder, name), "rb") as f:
            h.update(name.encode() + f.read())
    return h.hexdigest()


@pytest.fixture(scope="module")
def job(tmp_path_factory, speech_wav, speaker_png, tiny_model):
    out = str(tmp_path_factory.mktemp("job") / "out")
    res = run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(fps=25, seed=3))
    return out, res


def test_end_to_end_writes_frames_overlay_regions(job):
    out, res = job
    frames = sorted(os.listdir(os.path.join(out, "frames")))
    overlay = sorted(os.listdir(os.path.join(out, "overlay")))
    assert len(frames) == res["frames"] == 55          # 2.2 s at 25 fps
    assert frames[0] == "frame_000001.png" and frames == overlay
    spec = oiio.ImageInput.open(os.path.join(out, "overlay", overlay[0])).spec()
    assert spec.nchannels == 4 and spec.width == 64
    reg = json.load(open(os.path.join(out, "regions.json")))
    assert reg["n_frames"] == 55 and reg["num_regions"] == 10 and len(reg["frames"]) == 55
    mu = np.array(reg["frames"][10]["mu"])
    cov = np.array(reg["frames"][10]["cov"])
    assert mu.shape == (10, 2) and cov.shape == (10, 2, 2)
    assert np.allclose(cov, cov.transpose(0, 2, 1)) and np.all(np.linalg.eigvalsh(cov) > -1e-3)
    assert not [n for n in os.listdir(os.path.dirname(out)) if ".partial" in n]


def test_same_seed_gives_identical_frames(job, tmp_path, speech_wav, speaker_png, tiny_model):
    out, _ = job
    again = str(tmp_path / "again")
    run_job(speech_wav, speaker_png, tiny_model, again, GenerateOptions(fps=25, seed=3))
    assert _digest(os.path.join(out, "frames")) == _digest(os.path.join(again, "frames"))
    assert _digest(os.path.join(out, "overlay")) == _digest(os.path.join(again, "overlay"))


@pytest.mark.parametrize("fps,expected", [(24, 53), (30, 66), (60, 132), (30000 / 1001, 66)])
def test_frame_count_follows_fps(fps, expected, tmp_path, speech_wav, speaker_png, tiny_model):
    res = run_job(speech_wav, speaker_png, tiny_model, str(tmp_path / "o"),
                  GenerateOptions(fps=fps, overlay=False, fmt="exr"))
    assert res["frames"] == expected
    files = os.listdir(tmp_path / "o" / "frames")
    assert len(files) == expected and files[0].endswith(".exr")


def test_forced_frame_count(tmp_path, speech_wav, speaker_png, tiny_model):
    res = run_job(speech_wav, speaker_png, tiny_model, str(tmp_path / "o"),
                  GenerateOptions(fps=25, frames=70, overlay=False))
    assert res["frames"] == 70 and len(os.listdir(tmp_path / "o" / "frames")) == 70


def test_resample_time_mapping():
    T, K = 26, 3
    mu = torch.arange(T, dtype=torch.float32)[:, None, None].expand(T, K, 2).clone()
    Lp = torch.ones(T, K, 3)
    m = Motion(mu, Lp)
    out_mu, out_L = resample_motion(m, 31, 30.0)       # 1 s at 30 fps from 25 fps
    # frame n shows native time n/30 s = native index n * 25/30
    assert torch.allclose(out_mu[:, 0, 0], torch.arange(31) * 25 / 30, atol=1e-5)
    assert audio_frames_needed(31, 30.0) >= 26


def test_parse_fps():
    assert parse_fps("30000/1001") == pytest.approx(29.97002997)
    assert parse_fps("25") == 25.0
    with pytest.raises(AngieInputError):
        parse_fps("fast")


def test_cli_infer_json_progress(tmp_path, speech_wav, speaker_png, tiny_model):
    out = tmp_path / "cli out ü"
    r = subprocess.run([sys.executable, "-m", "core", "infer", "--audio", speech_wav, "--image", speaker_png,
                        "--model", tiny_model, "--out", str(out), "--fps", "25", "--frames", "12",
                        "--progress", "json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in r.stdout.splitlines()]
    assert events[-1]["event"] == "done" and events[-1]["frames"] == 12
    prog = [e for e in events if e["event"] == "progress"]
    assert prog and prog[-1]["done"] == prog[-1]["total"] == 12
    assert len(os.listdir(out / "frames")) == 12


def test_cli_bad_input_is_one_line(tmp_path, speaker_png, tiny_model):
    r = subprocess.run([sys.executable, "-m", "core", "infer", "--audio", str(tmp_path / "nope.wav"),
                        "--image", speaker_png, "--model", tiny_model, "--out", str(tmp_path / "o"),
                        "--progress", "json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    ev = json.loads(r.stdout.strip().splitlines()[-1])
    assert ev["event"] == "error" and "nope.wav" in ev["message"]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()
