"""End to end: a randomly initialised tiny model from a real audio file to written frames.

Full jobs are few (each costs seconds on a busy 2-core machine): the module's 25 fps job
with overlay, its rerun with another batch size, one fractional-rate EXR job with a
forced frame count, and the two command-line runs.  Frame counts at other rates are
checked on the counting function the job uses."""
import errno
import hashlib
import json
import os
import subprocess
import sys
import threading

import numpy as np
import OpenImageIO as oiio
import pytest
import torch

from core.audio import audio_duration, load_audio
from core.errors import AngieCancelled, AngieInputError
from core.framerate import parse_fps
from core.infer import run_job
from core.motion import Motion, audio_frames_needed, output_frames, resample_motion
from core.options import GenerateOptions
from core.render import FrameRenderer
import helpers  # noqa: E402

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


def _pngs(folder):
    return [oiio.ImageInput.open(os.path.join(folder, n)).read_image("uint8").astype(int)
            for n in sorted(os.listdir(folder))]


def test_same_seed_and_settings_give_identical_bytes_another_batch_within_one_level(
        job, tmp_path, speech_wav, speaker_png, tiny_model):
    """The contract: the same seed and settings give the same bytes on the same machine.
    The batch size is a setting: another one may move a pixel by one 8-bit level (the
    convolutions sum in another order), never more, and leaves the regions as they were."""
    out, _ = job
    same = str(tmp_path / "same")
    run_job(speech_wav, speaker_png, tiny_model, same, GenerateOptions(fps=25, seed=3))
    for sub in ("frames", "overlay"):
        assert _digest(os.path.join(out, sub)) == _digest(os.path.join(same, sub))
    other = str(tmp_path / "other")
    run_job(speech_wav, speaker_png, tiny_model, other, GenerateOptions(fps=25, seed=3, batch_size=3))
    for a, b in zip(_pngs(os.path.join(out, "frames")), _pngs(os.path.join(other, "frames"))):
        assert np.abs(a - b).max() <= 1
    for name in ("regions.json",):
        with open(os.path.join(out, name), "rb") as a, open(os.path.join(same, name), "rb") as b, \
                open(os.path.join(other, name), "rb") as c:
            ra, rb, rc = a.read(), b.read(), c.read()
        assert ra == rb == rc


@pytest.mark.parametrize("fps,expected", [(24, 53), (25, 55), (30, 66), (60, 132), (30000 / 1001, 66)])
def test_frame_count_follows_fps(fps, expected, speech_wav):
    # the count run_job uses (the 25 fps job above and the fractional one below run it in full)
    duration = audio_duration(load_audio(speech_wav, 16000), 16000)
    assert output_frames(duration, fps) == expected
    assert output_frames(duration, fps, frames=70) == 70


def test_forced_frame_count_fractional_fps_exr(tmp_path, speech_wav, speaker_png, tiny_model):
    # more frames than the audio covers, at 29.97 fps, as EXR, without the overlay
    res = run_job(speech_wav, speaker_png, tiny_model, str(tmp_path / "o"),
                  GenerateOptions(fps=30000 / 1001, frames=70, overlay=False, fmt="exr"))
    assert res["frames"] == 70 and res["fps"] == pytest.approx(29.97002997)
    files = sorted(os.listdir(tmp_path / "o" / "frames"))
    assert len(files) == 70 and files[0] == "frame_000001.exr" and files[-1] == "frame_000070.exr"
    assert not (tmp_path / "o" / "overlay").exists()
    reg = json.load(open(tmp_path / "o" / "regions.json"))
    assert reg["n_frames"] == 70 and len(reg["frames"]) == 70 and reg["fps"] == pytest.approx(29.97002997)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_batched_rendering_matches_frame_by_frame_and_the_plain_modules(tiny_model, precision):
    from core.models.angie import load_model
    from core.regions import L_to_cov
    model = load_model(tiny_model)
    torch.manual_seed(1)
    source = torch.rand(1, 3, 64, 64)
    r = FrameRenderer(model, source, precision)
    assert r.precision == precision
    mu = r.mu0[None] + 0.05 * torch.randn(5, 10, 2)
    Lp = r.Lp0[None] + 0.01 * torch.randn(5, 10, 3)
    batched = r.render(mu, Lp)
    assert batched.dtype == torch.float32 and torch.equal(batched, r.render(mu, Lp))   # deterministic
    one_by_one = torch.cat([r.render(mu[i:i + 1], Lp[i:i + 1]) for i in range(5)])
    with torch.no_grad():                    # the naive way: the modules themselves, frame by frame
        plain = []
        for i in range(5):
            reg = model.region_predictor(source)
            prep = model.flow.prepare_source(source, reg)
            out = model.flow.forward_prepared(prep, {"mu": mu[i:i + 1], "cov": L_to_cov(Lp[i:i + 1])})
            plain.append(model.generator.decode(model.generator.encode(source), out["flow"], out["occlusion"]))
        plain = torch.cat(plain)
    if precision == "fp32":
        torch.testing.assert_close(batched, one_by_one, rtol=0, atol=1e-5)
        torch.testing.assert_close(batched, plain, rtol=0, atol=1e-4)
    else:                                    # bf16 convolutions, fp32 geometry
        mse = float(((batched - plain) ** 2).mean())
        assert 10 * np.log10(1 / mse) >= 45
        assert float((batched - one_by_one).abs().max()) < 0.05
    assert torch.equal(r.mu0, model.region_predictor(source)["mu"][0])     # regions: fp32 modules
    assert all(p.dtype == torch.float32 for p in model.parameters())       # the model is left as it was


def test_refine_in_chunks_matches_whole(tiny_model):
    from core.models.angie import load_model
    refiner = load_model(tiny_model).refine
    torch.manual_seed(2)
    m = torch.randn(1, 40, 28, 12)
    with torch.inference_mode():
        whole = refiner(m)
        assert torch.equal(refiner(m, chunk=40), whole)
        assert torch.allclose(refiner(m, chunk=16), whole, atol=1e-5)


def test_writer_error_reaches_the_job_and_keeps_the_previous_result(tmp_path, speech_wav, speaker_png,
                                                                     tiny_model, monkeypatch):
    from core.writer import SequenceWriter
    out = str(tmp_path / "o")
    run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(fps=25, frames=6, overlay=False))
    before = _digest(os.path.join(out, "frames"))
    calls = []

    def full(self, path, array):
        calls.append(path)
        if len(calls) > 5:
            raise OSError(errno.ENOSPC, "No space left on device")
        return original(self, path, array)
    original = SequenceWriter._write_file
    monkeypatch.setattr(SequenceWriter, "_write_file", full)
    with pytest.raises(AngieInputError, match="disk full"):
        run_job(speech_wav, speaker_png, tiny_model, out, GenerateOptions(fps=25, frames=40, overlay=False))
    assert _digest(os.path.join(out, "frames")) == before
    assert not [n for n in os.listdir(tmp_path) if ".partial" in n]


def test_cancel_leaves_nothing(tmp_path, speech_wav, speaker_png, tiny_model):
    cancel = threading.Event()
    cancel.set()
    with pytest.raises(AngieCancelled):
        run_job(speech_wav, speaker_png, tiny_model, str(tmp_path / "o"),
                GenerateOptions(fps=25, frames=8, overlay=False), cancel=cancel)
    assert os.listdir(tmp_path) == []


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
                        "--batch-size", "5", "--progress", "json"],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in r.stdout.splitlines()]
    assert [e["name"] for e in events if e["event"] == "stage"] == ["load", "features", "motion"]
    assert events[-1]["event"] == "done" and events[-1]["frames"] == 12
    prog = [e for e in events if e["event"] == "progress"]
    assert [e["done"] for e in prog] == [5, 10, 12] and prog[-1]["total"] == 12
    assert len(os.listdir(out / "frames")) == 12 and len(os.listdir(out / "overlay")) == 12


def test_cli_bad_input_is_one_line(tmp_path, speaker_png, tiny_model):
    r = subprocess.run([sys.executable, "-m", "core", "infer", "--audio", str(tmp_path / "nope.wav"),
                        "--image", speaker_png, "--model", tiny_model, "--out", str(tmp_path / "o"),
                        "--progress", "json"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2
    ev = json.loads(r.stdout.strip().splitlines()[-1])
    assert ev["event"] == "error" and "nope.wav" in ev["message"]
    assert "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_an_output_that_cannot_be_written_fails_before_any_work(tmp_path, speech_wav, speaker_png,
                                                                 monkeypatch):
    """The output folder is checked first: a file in its way is reported before the model
    is even opened (no minutes of features and GPT before the refusal), and nothing is left."""
    import core.models.angie as angie
    opened = []

    def load_model(*a, **k):
        opened.append(a)
        raise AssertionError("the model was opened")
    monkeypatch.setattr(angie, "load_model", load_model)
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    before = sorted(os.listdir(tmp_path))
    with pytest.raises(AngieInputError, match="a file is in the way"):
        run_job(speech_wav, speaker_png, str(tmp_path / "model.safetensors"), str(blocker / "out"),
                GenerateOptions())
    assert opened == [] and sorted(os.listdir(tmp_path)) == before


def test_another_drift_anchor_only_without_refinement(tiny_model):
    """The refiner's residuals belong to the pattern it was trained against: another
    anchor with refinement is refused; without refinement it changes the motion."""
    from core.models.angie import load_model
    from core.motion import predict_motion
    model = load_model(tiny_model)
    mfcc = np.zeros((24, 28, 12), np.float32)
    onset = np.zeros((3, model.cfg.audio.onset_dim), np.float32)
    mu0, Lp0 = torch.zeros(model.cfg.num_regions, 2), torch.ones(model.cfg.num_regions, 3) * 0.2
    with pytest.raises(AngieInputError, match="drift anchor"):
        predict_motion(model, mfcc, onset, mu0, Lp0, GenerateOptions(anchor_s=0.0))
    same = predict_motion(model, mfcc, onset, mu0, Lp0, GenerateOptions(anchor_s=6.0, refine=False))
    own = predict_motion(model, mfcc, onset, mu0, Lp0, GenerateOptions(refine=False))
    plain = predict_motion(model, mfcc, onset, mu0, Lp0, GenerateOptions(anchor_s=0.0, refine=False))
    assert torch.equal(same.mu, own.mu)
    assert not torch.equal(plain.mu, own.mu)


def test_motion_in_blocks_agrees_with_the_whole_sequence(monkeypatch, one_thread):
    """Issue 19: beyond one block the motion stage runs block by block.  On the shipped
    model, with and without refinement (VQ decoder with code margins, the drift anchor's
    sum and the refinement's BiLSTM carrying their states from block to block, also the
    plain sum of anchor 0), every frame within float error of the whole sequence, also
    at the seams; resampling in blocks gives the same numbers."""
    from core import audio as audio_mod
    from core import motion as M
    from core.images import load_reference
    from core.models.angie import load_model
    from helpers import speechlike
    model = load_model(helpers.SAMPLE_MODEL)
    r = FrameRenderer(model, load_reference(os.path.join(ROOT, "samples", "speaker.png"),
                                            model.cfg.image_size)[0])
    n = 1300                            # blocks of 400 frames and a short last one
    mfcc, codes = audio_mod.motion_inputs(speechlike(n / 25 + 0.5), n, model.cfg)

    def run(opts, block=None):
        return M.predict_motion(model, mfcc, codes, r.mu0, r.Lp0, opts, block=block)
    for opts in (GenerateOptions(refine=False), GenerateOptions(refine=False, anchor_s=0.0),
                 GenerateOptions()):
        whole, blocked = run(opts), run(opts, block=400)
        assert torch.equal(whole.codes_mu, blocked.codes_mu)
        assert (whole.mu - blocked.mu).abs().max() < 1e-5 and (whole.Lp - blocked.Lp).abs().max() < 1e-5
    ref = run(GenerateOptions())
    plain = run(GenerateOptions(refine=False))
    assert (ref.mu - plain.mu).abs().max() > 1e-3       # the refinement is there to agree on
    mu, Lp = resample_motion(ref, 1500, 37.5)
    monkeypatch.setattr(M, "_RESAMPLE_BLOCK", 97)
    mu2, Lp2 = resample_motion(ref, 1500, 37.5)
    assert torch.equal(mu, mu2) and torch.equal(Lp, Lp2)
