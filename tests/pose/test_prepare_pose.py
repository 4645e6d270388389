"""`prepare --pose` on a real person: MediaPipe's joints of the astronaut picture
(tests/data/astronaut_256.jpg) in a short mp4 and in frame folders, where the picture is
and where its shifts move it, and `train --part-prior` on the result.  Needs mediapipe
0.10.21 (.venv-pose: `make test-pose`)."""
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from helpers import ROOT, run_core, speechlike, write_config, write_image, write_video, write_wav

PICTURE = os.path.join(ROOT, "tests", "data", "astronaut_256.jpg")
SIDE = 256
# Measured once on the still picture (MediaPipe 0.10.21, model_complexity 1, tracking mode)
# and checked by eye: the nose on the tip of the nose (+-1 px); the shoulders, under the
# suit, where MediaPipe puts them, beside the neck ring.  Fractions of the side.
NOSE = (0.431, 0.253)
R_SHOULDER = (0.212, 0.456)         # the person's right: the image's left
L_SHOULDER = (0.586, 0.475)
TOL = 0.02                          # 5 px of 256
# the mp4: 384 x 320, prepare's centre square x 32..352 (side 320), the picture in its
# middle, 32 px from each side, so that its shift never pushes the person out of frame
# (MediaPipe's body changes where the picture's edge cuts it)
W, H, SQ = 384, 320, 320
SHIFT = (16, 8)                     # the picture moves 16 px right, 8 px down


def picture():
    from core.images import read_picture
    img = read_picture(PICTURE)
    assert img.shape == (SIDE, SIDE, 3)
    return img


def placed(img, dx, dy, width, height):
    """A width x height frame: the picture in the middle, moved by (dx, dy), its edge
    pixels repeated around it (a shift that uncovers nothing new)."""
    px, py = (width - SIDE) // 2, (height - SIDE) // 2
    pad = 16
    canvas = np.pad(img, ((py + pad, py + pad), (px + pad, px + pad), (0, 0)), mode="edge")
    return canvas[pad - dy:pad - dy + height, pad - dx:pad - dx + width]


def blank(width, height):
    return np.full((height, width, 3), 128, np.uint8)


# the mp4's timeline: no person first, still, a ramp to SHIFT, held, one empty frame
N_FRAMES = 50
BLANK = {0, 1, 2, 3, 40}
STILL = range(6, 20)                # (MediaPipe's smoothing settles after 2 frames)
HELD = range(30, 40)


def shift_at(t):
    a = float(np.clip((t - 20) / 8.0, 0.0, 1.0))
    return int(round(a * SHIFT[0])), int(round(a * SHIFT[1]))


@pytest.fixture(scope="module")
def footage(tmp_path_factory):
    base = tmp_path_factory.mktemp("posedata")
    img = picture()
    src = base / "video"
    src.mkdir()
    frames = [blank(W, H) if t in BLANK else placed(img, *shift_at(t), W, H)
              for t in range(N_FRAMES)]
    write_video(src / "astronaut.mp4", np.stack(frames), 25, speechlike(N_FRAMES / 25 + 0.3), 16000)
    return base, str(src), write_config(base)


@pytest.fixture(scope="module")
def prepared(footage):
    base, src, cfg = footage
    data = str(base / "data")
    r = run_core(["prepare", "--src", src, "--out", data, "--config", cfg, "--pose"])
    assert r.returncode == 0, r.stderr
    return data, r


def _video(data):
    with open(os.path.join(data, "index.json")) as f:
        idx = json.load(f)
    (v,) = idx["videos"]
    d = os.path.join(data, "videos", v["id"])
    with open(os.path.join(d, "meta.json")) as f:
        meta = json.load(f)
    return v, d, meta


def in_square(p):
    """Fractions of the picture -> fractions of the mp4's prepared square."""
    return (np.asarray(p) * SIDE + (SQ - SIDE) / 2) / SQ


def test_the_joints_are_where_the_picture_shows_them(prepared):
    data, r = prepared
    v, d, meta = _video(data)
    assert v.get("joints") is True
    from core.lab.synth_draw import POINTS
    assert meta["joints_2d_names"] == list(POINTS)
    assert meta["joints_2d_source"] == "mediapipe 0.10.21 pose, model_complexity 1"
    assert "fraction of the prepared square's side" in meta["joints_2d_units"]
    n = meta["n_frames"]
    assert n >= 48
    j = np.load(os.path.join(d, "joints.npy"))
    vis = np.load(os.path.join(d, "joints_visibility.npy"))
    assert j.shape == (n, 13, 2) and j.dtype == np.float32
    assert vis.shape == (n, 13) and vis.dtype == np.float32
    k = {name: i for i, name in enumerate(POINTS)}
    still = j[list(STILL)].mean(0)
    for name, want in (("nose", NOSE), ("r_shoulder", R_SHOULDER), ("l_shoulder", L_SHOULDER)):
        got = still[k[name]]
        assert np.abs(got - in_square(want)).max() < TOL, (name, got * SQ, in_square(want) * SQ)
        assert vis[list(STILL), k[name]].min() > 0.9, name
    # the person's right shoulder is on the image's left, both below the nose, the neck
    # between them and the head top above the nose
    assert still[k["r_shoulder"], 0] < still[k["nose"], 0] < still[k["l_shoulder"], 0]
    assert np.allclose(still[k["neck"]], 0.5 * (still[k["r_shoulder"]] + still[k["l_shoulder"]]), atol=1e-5)
    assert still[k["head_top"], 1] < still[k["nose"], 1] - 0.1
    assert abs(still[k["head_top"], 0] - still[k["nose"], 0]) < 0.06
    # the picture's shift moves the joints by as much: each of these by SHIFT within 5 px
    # (MediaPipe's own wobble on this picture, measured: up to 4 px, the shoulders under
    # the suit), their mean within 2.5 px (measured: 1.3)
    moved = (j[list(HELD)].mean(0) - still) * SQ
    near = [k[name] for name in ("head_top", "nose", "r_shoulder", "l_shoulder")]
    assert np.abs(moved[near] - SHIFT).max() < 5.0, moved[near]
    assert np.abs(moved[near].mean(0) - SHIFT).max() < 2.5, moved[near]


def test_frames_without_a_person_carry_the_nearest_joints_with_visibility_zero(prepared):
    data, r = prepared
    _, d, meta = _video(data)
    j = np.load(os.path.join(d, "joints.npy"))
    vis = np.load(os.path.join(d, "joints_visibility.npy"))
    for t in (0, 1, 2, 3):                        # before the first person: its joints
        assert np.array_equal(j[t], j[4]) and not vis[t].any()
    assert np.array_equal(j[40], j[39]) and not vis[40].any()
    assert vis[4:40, 1].min() > 0.9 and vis[41:, 1].min() > 0.9
    assert meta["pose_frames_with_person"] == meta["pose_source_frames"] - len(BLANK)
    assert "pose: a person in" in r.stderr


def test_train_accepts_the_dataset_with_the_part_prior(prepared, footage, tmp_path):
    data, _ = prepared
    _, _, cfg = footage
    out = tmp_path / "run"
    r = run_core(["train", "--stage", "motion", "--config", cfg, "--data", data, "--out", out,
                  "--steps", "2", "--batch", "2", "--part-prior", "10", "--threads", "1"])
    assert r.returncode == 0, r.stderr
    from core.checkpoint import read_header
    meta = read_header(str(out / "motion.safetensors"))[0]
    assert json.loads(meta["part_prior"]) == {"weight": 10.0, "steps": 0}


def test_prepare_without_pose_redoes_the_video_without_joints(footage, prepared, tmp_path):
    _, src, cfg = footage
    data = str(tmp_path / "data")
    shutil.copytree(prepared[0], data)
    r = run_core(["prepare", "--src", src, "--out", data, "--config", cfg])
    assert r.returncode == 0, r.stderr
    assert "(reused)" not in r.stderr
    v, d, meta = _video(data)
    assert "joints" not in v and "joints_2d_names" not in meta
    assert not os.path.exists(os.path.join(d, "joints.npy"))
    assert not os.path.exists(os.path.join(d, "joints_visibility.npy"))
    r = run_core(["prepare", "--src", src, "--out", prepared[0], "--config", cfg, "--pose"])
    assert r.returncode == 0 and "(reused)" in r.stderr, r.stderr       # same settings: kept


def test_frame_folders_no_person_and_synthetic_joints(tmp_path):
    """A portrait frame folder (prepare's load_reference path: centre square y 32..288)
    gets MediaPipe's joints; a synthetic folder keeps its own joints_2d; a video with no
    person warns in one line and has no joints."""
    img = picture()
    src = tmp_path / "src"
    wav = speechlike(1.7)
    person = src / "portrait"
    (person / "frames").mkdir(parents=True)
    for t in range(40):
        write_image(person / "frames" / f"{t:04d}.png", placed(img, 0, 0, 256, 320))
    write_wav(person / "audio.wav", wav)
    syn = src / "synthetic"
    (syn / "frames").mkdir(parents=True)
    for t in range(40):
        write_image(syn / "frames" / f"{t:04d}.png", placed(img, 0, 0, 256, 256))
    write_wav(syn / "audio.wav", wav)
    own = np.random.default_rng(0).uniform(0, 256, (40, 13, 2))
    names = [f"j{i}" for i in range(13)]
    (syn / "meta.json").write_text(json.dumps({"fps": 25.0, "joints_2d": own.tolist(),
                                               "joints_2d_names": names}))
    rng = np.random.default_rng(1)
    empty = rng.integers(100, 140, (40, 256, 256, 3), dtype=np.uint8)
    write_video(src / "empty.mp4", empty, 25, wav, 16000)
    data = str(tmp_path / "data")
    r = run_core(["prepare", "--src", src, "--out", data, "--config", write_config(tmp_path), "--pose"])
    assert r.returncode == 0, r.stderr
    idx = json.loads(open(os.path.join(data, "index.json")).read())
    by = {v["id"]: v for v in idx["videos"]}
    assert set(by) == {"portrait", "synthetic", "empty"}

    assert by["portrait"].get("joints") is True
    j = np.load(os.path.join(data, "videos", "portrait", "joints.npy"))
    from core.lab.synth_draw import POINTS
    k = {name: i for i, name in enumerate(POINTS)}
    for name, want in (("nose", NOSE), ("r_shoulder", R_SHOULDER), ("l_shoulder", L_SHOULDER)):
        assert np.abs(j[4:, k[name]].mean(0) - want).max() < TOL, (name, j[4:, k[name]].mean(0))

    assert by["synthetic"].get("joints") is True
    d = os.path.join(data, "videos", "synthetic")
    meta = json.loads(open(os.path.join(d, "meta.json")).read())
    assert meta["joints_2d_names"] == names and "joints_2d_source" not in meta
    assert np.allclose(np.load(os.path.join(d, "joints.npy")), own[:meta["n_frames"]] / 256, atol=1e-6)
    assert not os.path.exists(os.path.join(d, "joints_visibility.npy"))

    assert "joints" not in by["empty"]
    assert not os.path.exists(os.path.join(data, "videos", "empty", "joints.npy"))
    warn = [ln for ln in r.stderr.splitlines() if "no person" in ln]
    assert len(warn) == 1 and "empty" in warn[0] and "no joints" in warn[0], r.stderr


def test_core_never_imports_mediapipe_without_pose(footage, tmp_path):
    _, src, cfg = footage
    code = ("import sys; sys.argv = ['x']; import core.cli, core.infer, core.training.speaker; "
            "from core.training.data import main; "
            f"assert main(['--src', {src!r}, '--out', {str(tmp_path / 'd')!r}, '--config', {cfg!r}]) == 0; "
            "assert 'mediapipe' not in sys.modules, 'imported'; print('ok')")
    env = dict(os.environ, PYTHONPATH=ROOT)
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def test_env_reports_mediapipe_without_importing_it():
    """The add-on's dependency check reads `core env --json`: MediaPipe's version (what
    Body Parts needs) without the seconds its import takes."""
    code = ("import sys, json; from core.envinfo import describe; d = describe(); "
            "assert 'mediapipe' not in sys.modules; print(json.dumps(d))")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=ROOT),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["mediapipe"] == "0.10.21"


def test_the_names_are_synths_and_the_head_top_follows_the_face():
    from core.lab.synth_draw import POINTS
    from core.training import joints2d as J
    assert J.POINTS == POINTS
    # a face turned 90 degrees (lying on its right side: up is the image's -x), eyes 0.1
    # apart from the mouth, ears 0.15 apart: the head top 1.75 * 0.1 beyond the eyes
    lm = np.zeros((33, 4))
    lm[:, 3] = 1.0
    lm[[J._L_EYE, J._R_EYE], :2] = [(0.5, 0.47), (0.5, 0.53)]
    lm[[J._MOUTH_L, J._MOUTH_R], :2] = [(0.6, 0.48), (0.6, 0.52)]
    lm[[J._L_EAR, J._R_EAR], :2] = [(0.55, 0.425), (0.55, 0.575)]
    lm[J._L_EYE, 3] = 0.7
    top, v = J.head_top(lm)
    assert np.allclose(top, (0.5 - 0.175, 0.5)) and v == 0.7
    # seen nodding (the eye-to-mouth distance foreshortened): the ears' width decides
    lm[[J._MOUTH_L, J._MOUTH_R], 0] = 0.52
    top, _ = J.head_top(lm)
    assert np.allclose(top, (0.5 - 0.8 * 0.15, 0.5))


def test_train_speaker_with_pose_and_the_part_prior(footage, tmp_path):
    """Real footage to a model with the part prior in one call: --pose prepares the
    joints, --part-prior reaches the motion stage and the model's header."""
    _, src, cfg = footage
    run, out = tmp_path / "run", tmp_path / "m.safetensors"
    args = ["train-speaker", "--src", src, "--run", run, "--model-out", out, "--config", cfg,
            "--pose", "--part-prior", "10", "--steps-motion", "2", "--steps-vq", "2",
            "--steps-gpt", "2", "--batch-motion", "2", "--batch-vq", "2", "--batch-gpt", "2",
            "--threads", "1"]
    r = run_core(args)
    assert r.returncode == 0, r.stderr
    (v,) = json.loads((run / "data" / "index.json").read_text())["videos"]
    assert v.get("joints") is True
    from core.checkpoint import read_header
    meta = read_header(str(out))[0]
    assert json.loads(meta["part_prior"]) == {"weight": 10.0, "steps": 0}
    assert json.loads(meta["region_parts"])[:4] == ["head", "neck", "torso", "hips"]
    # the same call again reuses everything; without --part-prior the finished motion
    # stage is not taken as done: a one-line refusal names the option and the fix, and the
    # model is untouched
    r = run_core(args)
    assert r.returncode == 0 and "train motion: already trained" in r.stdout + r.stderr, r.stderr
    before = out.read_bytes()
    r = run_core(args[:args.index("--part-prior")] + args[args.index("--part-prior") + 2:])
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert "part_prior: 10.0 vs 0.0" in last and "delete" in last and "motion" in last, last
    assert out.read_bytes() == before
