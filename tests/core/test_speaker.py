"""`python -m core train-speaker`: footage vetting (real mp4 files encoded with PyAV: the
synthetic speaker with its speech, one without sound, a 2-second one, a text file and a
PNG renamed .mp4), fine-tuning refusals, a pause by SIGTERM mid-stage that resumes to the
bytes of an uninterrupted run, and the model header the add-on lists."""
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import soundfile as sf

from helpers import (ROOT, SAMPLE_MODEL, run_core, speaker_picture, speechlike, write_config, write_image,
                     write_speaker_mp4)

HOOKS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "train_hooks.py")
SAMPLE = SAMPLE_MODEL
ENV = {"OMP_NUM_THREADS": "1", "SOURCE_DATE_EPOCH": "1700000000"}


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    d = tmp_path_factory.mktemp("footage")
    f = {"good": write_speaker_mp4(d / "presenter.mp4", seconds=4.0, seed=0),
         "mute": write_speaker_mp4(d / "mute.mp4", seconds=4.0, seed=1, sound=False),
         "short": write_speaker_mp4(d / "short.mp4", seconds=2.0, seed=2),
         "text": str(d / "notes.mp4"), "still": str(d / "photo.mp4")}
    with open(f["text"], "w") as fh:
        fh.write("not a video\n" * 20)
    png = write_image(d / "photo.png", speaker_picture(64))
    shutil.copy(png, f["still"])
    f["cfg"] = write_config(d)
    f["dir"] = d
    return f


def _args(footage, run, out, *more):
    return ["train-speaker", "--videos", footage["good"], footage["mute"], footage["text"],
            "--run", str(run), "--model-out", str(out), "--name", "Presenter A",
            "--config", footage["cfg"], "--steps-motion", "2", "--steps-vq", "4", "--steps-gpt", "2",
            "--batch-motion", "2", "--batch-vq", "4", "--batch-gpt", "4", "--device", "cpu",
            "--threads", "1", "--progress", "json", *more]


def _events(stdout):
    return [json.loads(x) for x in stdout.splitlines() if x.startswith("{")]


def _sha(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


@pytest.fixture(scope="module")
def trained(footage, tmp_path_factory):
    base = tmp_path_factory.mktemp("speaker")
    run, out = base / "run", base / "models" / "presenter.safetensors"
    r = run_core(_args(footage, run, out), env=ENV, timeout=300)
    return r, run, out


def test_unusable_footage_is_listed_and_none_usable_refused(footage, tmp_path):
    """The tiny preset's clip is 96 frames (3.84 s): the 2-second clip is too short."""
    run, out = tmp_path / "run", tmp_path / "m.safetensors"
    files = [footage[k] for k in ("mute", "short", "text", "still")]
    r = run_core(["train-speaker", "--videos", *files, str(tmp_path / "missing.mp4"), "--run", str(run),
                  "--model-out", str(out), "--config", "tiny", "--progress", "json"], env=ENV, timeout=120)
    assert r.returncode == 2, r.stderr
    err = r.stderr.splitlines()
    expect = {footage["mute"]: "no audio stream", footage["short"]:
              "too short: 2.0 s, shorter than one training clip (96 frames = 3.84 s at 25 fps)",
              footage["text"]: "unreadable: not a video file", footage["still"]: "a still image",
              str(tmp_path / "missing.mp4"): "does not exist"}
    for path, why in expect.items():
        assert any(x.startswith(f"angie: skipped {path}: ") and why in x for x in err), (path, r.stderr)
    ev = _events(r.stdout)
    assert [e["file"] for e in ev if e["event"] == "skipped"] == list(expect)
    assert ev[-1]["event"] == "error" and "no usable footage" in ev[-1]["message"]
    assert "\n" not in ev[-1]["message"] and "Traceback" not in r.stderr
    assert not any(e["event"] == "stage" for e in ev)
    assert not run.exists() and not out.exists()          # nothing written


def test_init_from_a_model_of_another_config_is_refused(footage, tmp_path):
    from core.errors import AngieInputError
    from core.training import train as T
    run, out = tmp_path / "run", tmp_path / "m.safetensors"
    r = run_core(["train-speaker", "--videos", footage["good"], "--run", str(run), "--model-out", str(out),
                  "--config", footage["cfg"], "--init-from", SAMPLE], env=ENV, timeout=120)
    assert r.returncode == 2, r.stderr
    line = r.stderr.strip().splitlines()[-1]
    from core.checkpoint import peek
    differs = f"image_size {peek(SAMPLE)[0].image_size} vs 32"
    assert line.startswith("angie: error: --init-from ") and differs in line, line
    assert "fine-tune with the model's own config" in line
    assert not run.exists() and not out.exists()
    # the same check guards `train --init-from`, before any work
    with pytest.raises(AngieInputError, match=differs):
        T.main(["--all", "--config", footage["cfg"], "--data", str(tmp_path / "nodata"),
                "--out", str(tmp_path / "r2"), "--init-from", SAMPLE])
    assert not (tmp_path / "r2").exists()


def test_a_mixed_list_trains_with_the_bad_files_listed(trained, footage):
    from core.checkpoint import model_info
    from core.models.angie import load_model
    r, run, out = trained
    assert r.returncode == 0, r.stderr
    ev = _events(r.stdout)
    skipped = [e for e in ev if e["event"] == "skipped"]
    assert [e["file"] for e in skipped] == [footage["mute"], footage["text"]]
    assert [e["name"] for e in ev if e["event"] == "stage"] == \
        ["prepare", "train motion", "train vq", "train gpt", "assemble"]
    steps = [e for e in ev if e["event"] == "progress" and e["stage"] == "train vq"]
    assert steps[-1]["done"] == steps[-1]["total"] == 4
    assert all(np.isfinite(e["loss"]) and e["eta_s"] >= 0 for e in steps)
    assert ev[-1]["event"] == "done" and ev[-1]["out"] == str(out) and ev[-1]["footage_files"] == 1
    info = model_info(out)                 # the header alone, what the add-on lists
    assert info["name"] == "Presenter A" and info["preset"] == "test-mini"
    assert info["footage_files"] == 1 and abs(info["footage_seconds"] - 4.0) < 0.05
    assert info["trained_at"] == "2023-11-14T22:13:20Z" and info["init_from"] == ""
    assert info["stages"] == ["motion", "vq", "gpt"] and info["steps"] == {"motion": 2, "vq": 4, "gpt": 2}
    assert load_model(str(out)).cfg.name == "test-mini"
    assert not [n for n in os.listdir(out.parent) if n != out.name]    # no temp file left


def test_sigterm_mid_stage_pauses_and_the_same_command_resumes_to_the_same_bytes(trained, footage, tmp_path):
    r0, _, straight = trained
    assert r0.returncode == 0, r0.stderr
    run, out = tmp_path / "run", tmp_path / "models" / "presenter.safetensors"
    env = dict(os.environ, PYTHONPATH=ROOT, **ENV)
    p = subprocess.Popen([sys.executable, HOOKS, "--pause-at", "vq:2", "--cli", *_args(footage, run, out)],
                         env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        lines, t0 = [], time.time()
        for line in p.stderr:
            lines.append(line)
            if "pausing in step 3" in line or time.time() - t0 > 200:
                break
        assert any("pausing in step 3" in x for x in lines), "".join(lines)
        p.send_signal(signal.SIGTERM)                   # mid-stage: step 3 of vq under way
        stdout, rest = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, "".join(lines) + rest
    assert "angie: paused at train vq step 3 of 4; run the same command to resume" in rest
    assert _events(stdout)[-1] == {"event": "paused", "message": "paused at train vq step 3 of 4; run the "
                                   "same command to resume", "stage": "train vq", "step": 3, "total": 4}
    from safetensors import safe_open
    with safe_open(str(run / "train" / "vq" / "ckpt.safetensors"), "pt") as f:
        assert f.metadata()["step"] == "3"
    assert not out.exists() and not (run / "train" / "vq.safetensors").exists()

    r = run_core(_args(footage, run, out), env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "resuming from" in r.stderr and "at step 3" in r.stderr
    ev = _events(r.stdout)
    assert not [e for e in ev if e["event"] == "progress" and e["stage"] in ("prepare", "train motion")]
    assert [e["done"] for e in ev if e["event"] == "progress" and e["stage"] == "train vq"] == [4]
    assert _sha(out) == _sha(straight)              # the same weights, bit for bit (and header)


def test_fine_tuning_starts_from_the_model_and_keeps_to_it(trained, footage, tmp_path):
    import torch

    from core.config import load_config
    from core.errors import AngieInputError
    from core.models.angie import load_model
    from core.training import train as T
    r0, run, model = trained
    assert r0.returncode == 0, r0.stderr
    cfg = load_config(footage["cfg"])
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res = T.stage_run("motion", cfg, str(run / "data"), str(tmp_path / "ft"), 1, 2, 1e-12, 5,
                          T.Dist("cpu"), ckpt_every=1000, log_every=1e9, init_model=str(model))
        res.execute()
    finally:
        torch.set_num_threads(n)
    init = dict(load_model(str(model)).named_parameters())
    got = dict(load_model(str(tmp_path / "ft" / "motion.safetensors"), stages_required=["motion"])
               .named_parameters())
    keys = [k for k in init if k.split(".")[0] in ("region_predictor", "flow", "generator")]
    assert keys and all(torch.allclose(got[k], init[k], atol=1e-6) for k in keys)   # lr 1e-12
    assert T.config_diff(cfg.to_dict(), cfg.to_dict()) == []
    other = dataclasses.replace(cfg, region=dataclasses.replace(cfg.region, num_regions=3))
    with pytest.raises(AngieInputError, match=r"\(model vs run: region\.num_regions 4 vs 3\); fine-tune"):
        T.check_init_model(str(model), other, ["motion"])
    # a run trained from scratch is not resumed as a fine-tuning (nor the other way round)
    with pytest.raises(AngieInputError, match="was trained from scratch, this run is fine-tuned from"):
        T.check_run_init(str(run / "train"), str(model))
    with pytest.raises(AngieInputError, match="fine-tuned from 'presenter.safetensors'.*trained from scratch"):
        T.check_run_init(str(tmp_path / "ft"), None)
    T.check_run_init(str(tmp_path / "ft"), str(model))              # the same model: fine
    # `train --all --init-from` a complete model (it has no pose extractor, which --all
    # does not train) gets past the check, to the next thing it needs: the data
    from core.checkpoint import peek
    assert "pose" not in peek(str(model))[1]
    with pytest.raises(AngieInputError) as e:
        T.main(["--all", "--config", footage["cfg"], "--data", str(tmp_path / "nodata"),
                "--out", str(tmp_path / "r3"), "--init-from", str(model)])
    assert "lacks the trained stage" not in str(e.value) and "nodata" in str(e.value), str(e.value)


NORMALISATIONS = ("vq.scale_mu", "vq.scale_L", "gpt.ref_mean", "gpt.ref_std",
                  "refine.mfcc_mean", "refine.mfcc_std", "refine.res_scale")


def test_fine_tuning_keeps_the_models_normalisations(trained, footage, tmp_path):
    """The vq and gpt stages fine-tuned from a model keep its normalisation buffers (the
    units its weights were learned in) instead of measuring them on the new footage; a
    stage trained from scratch measures them."""
    import torch

    from core.checkpoint import RESERVED_KEYS, load_checkpoint, save_checkpoint
    from core.config import load_config
    from core.models.angie import load_model
    from core.training import train as T
    r0, run, model = trained
    assert r0.returncode == 0, r0.stderr
    cfg, tensors, meta = load_checkpoint(str(model))
    for k in NORMALISATIONS:        # units no measurement on the footage would give
        tensors[k] = tensors[k] * 1.7 + 0.3
    shifted = str(tmp_path / "shifted.safetensors")
    save_checkpoint(shifted, cfg, tensors, meta["stages"].split(","),
                    {k: v for k, v in meta.items() if k not in RESERVED_KEYS})
    cfg = load_config(footage["cfg"])
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for init, out in ((shifted, "ft"), (None, "scratch")):
            (tmp_path / out).mkdir()
            for stage in ("vq", "gpt"):
                T.stage_run(stage, cfg, str(run / "data"), str(tmp_path / out), 1, 2, 1e-12, 5,
                            T.Dist("cpu"), ckpt_every=1000, log_every=1e9, stages_from=shifted,
                            init_model=init).execute()
    finally:
        torch.set_num_threads(n)
    for out, kept in (("ft", True), ("scratch", False)):
        got = {}
        for stage in ("vq", "gpt"):
            got.update(load_model(str(tmp_path / out / f"{stage}.safetensors"),
                                  stages_required=[stage]).stage_state([stage]))
        for k in NORMALISATIONS:
            same = torch.allclose(got[k], tensors[k], rtol=1e-6, atol=1e-7)
            assert same == kept, (out, k)


def test_a_footage_list_trains_on_parts_and_on_a_separate_sound(footage, tmp_path):
    """--footage-list (what the add-on writes for trimmed movie strips and the sound strips
    beside them): a part of a video with its own sound, and a silent video paired with a
    sound file from its second 0.5; the prepared data holds those parts, the sound file's
    samples, and a part shorter than a clip is left out with one line."""
    from core.audio import load_audio
    long = write_speaker_mp4(tmp_path / "long.mp4", seconds=6.0, seed=3)
    speech = str(tmp_path / "speech.wav")
    sf.write(speech, speechlike(6.0, seed=5), 16000, subtype="FLOAT")
    parts = [{"video": long, "start_s": 1.0, "end_s": 5.0},
             {"video": footage["mute"], "sound": speech, "sound_start_s": 0.5},
             {"video": long, "start_s": 5.0}]
    lst = tmp_path / "parts.json"
    lst.write_text(json.dumps(parts))
    run, out = tmp_path / "run", tmp_path / "m.safetensors"
    r = run_core(["train-speaker", "--footage-list", lst, "--run", run, "--model-out", out,
                  "--config", footage["cfg"], "--steps-motion", "1", "--steps-vq", "1", "--steps-gpt", "1",
                  "--batch-motion", "2", "--batch-vq", "4", "--batch-gpt", "4", "--device", "cpu",
                  "--threads", "1", "--progress", "json"], env=ENV, timeout=300)
    assert r.returncode == 0, r.stderr
    skipped = [e for e in _events(r.stdout) if e["event"] == "skipped"]
    assert len(skipped) == 1 and "[from 5 s]" in skipped[0]["file"] and "too short" in skipped[0]["reason"]
    idx = json.loads((run / "data" / "index.json").read_text())
    got = {v["id"]: v for v in idx["videos"]}
    assert got["long"]["n_frames"] == 100                       # 4 s of the 6 s video
    meta = json.loads((run / "data" / "videos" / "mute" / "meta.json").read_text())
    assert meta["sound"] == speech and meta["sound_start_s"] == 0.5
    wave = load_audio(str(run / "data" / "videos" / "mute" / "audio.wav"), 16000)
    ref = load_audio(speech, 16000)[8000:8000 + len(wave)]
    assert len(wave) >= 3.5 * 16000 and np.abs(wave - ref).max() < 1e-4
    # the part's frames are the whole video's frames from 1 s (frame 25) on
    os.makedirs(tmp_path / "whole")
    shutil.copy(long, tmp_path / "whole" / "long.mp4")
    r2 = run_core(["prepare", "--src", tmp_path / "whole", "--out", tmp_path / "full",
                   "--config", footage["cfg"]], env=ENV, timeout=120)
    assert r2.returncode == 0, r2.stderr
    whole = np.load(next((tmp_path / "full" / "videos").iterdir()) / "frames.npy")
    part = np.load(run / "data" / "videos" / "long" / "frames.npy")
    assert np.array_equal(part, whole[25:125]) and out.exists()


def test_a_footage_list_with_mistakes_is_refused_in_one_line(footage, tmp_path):
    cases = [([], "non-empty JSON list"),
             ([{"start_s": 1}], 'needs "video"'),
             ([{"video": footage["good"], "start_s": 3, "end_s": 2}], "0 <= start_s < end_s"),
             ([{"video": footage["good"], "speed": 2}], "unknown field(s) speed")]
    for i, (items, want) in enumerate(cases):
        lst = tmp_path / f"bad{i}.json"
        lst.write_text(json.dumps(items))
        r = run_core(["train-speaker", "--footage-list", lst, "--run", tmp_path / f"r{i}",
                      "--model-out", tmp_path / f"m{i}.safetensors", "--config", footage["cfg"]],
                     env=ENV, timeout=120)
        line = r.stderr.strip().splitlines()[-1]
        assert r.returncode == 2 and want in line, line
        assert not (tmp_path / f"r{i}").exists()
