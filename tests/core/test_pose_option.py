"""`prepare --pose` and `train-speaker --pose` without MediaPipe (this venv has none, and
the import is made to fail besides): a one-line refusal naming the fix before any work.
Also what does not need MediaPipe: the signature change and --part-prior's way to train.
The MediaPipe side itself is tests/pose (.venv-pose)."""
import os
import subprocess
import sys
import types

import pytest

from core.errors import AngieInputError
from core.training import data as D
from core.training import speaker as S
from helpers import ROOT, speechlike, write_config, write_video

# `python -m core ARGS` with the mediapipe import made to fail (None in sys.modules)
NO_MEDIAPIPE = ("import sys; sys.modules['mediapipe'] = None; from core.cli import main; "
                "sys.exit(main(sys.argv[1:]))")


def _core_without_mediapipe(args):
    env = dict(os.environ, PYTHONPATH=ROOT)
    return subprocess.run([sys.executable, "-c", NO_MEDIAPIPE, *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    base = tmp_path_factory.mktemp("poseopt")
    import numpy as np
    frames = np.full((40, 64, 64, 3), 128, np.uint8)
    src = base / "src"
    src.mkdir()
    write_video(src / "a.mp4", frames, 25, speechlike(1.8), 16000)
    return base, src, write_config(base)


def _assert_refusal(r):
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "--pose needs MediaPipe 0.10.21" in lines[0]
    assert "make env" in lines[0] and ".venv-pose" in lines[0]
    assert "pip install mediapipe==0.10.21" in lines[0]


def test_prepare_pose_without_mediapipe_is_refused_in_one_line(clip, tmp_path):
    _, src, cfg = clip
    out = tmp_path / "data"
    r = _core_without_mediapipe(["prepare", "--src", src, "--out", out, "--config", cfg, "--pose"])
    _assert_refusal(r)
    assert not out.exists()                          # before any work
    # the same command without --pose works in the same interpreter
    r = _core_without_mediapipe(["prepare", "--src", src, "--out", out, "--config", cfg])
    assert r.returncode == 0, r.stderr


def test_train_speaker_pose_without_mediapipe_is_refused_in_one_line(clip, tmp_path):
    _, src, cfg = clip
    run = tmp_path / "run"
    r = _core_without_mediapipe(["train-speaker", "--src", src, "--run", run, "--config", cfg,
                                 "--model-out", tmp_path / "m.safetensors", "--pose"])
    _assert_refusal(r)
    assert not run.exists()


def test_prepare_function_refuses_and_another_mediapipe_version_too(clip, tmp_path, monkeypatch):
    _, src, _ = clip
    from helpers import mini_cfg
    monkeypatch.setitem(sys.modules, "mediapipe", None)
    with pytest.raises(AngieInputError, match="make env"):
        D.prepare(str(src), str(tmp_path / "d1"), mini_cfg(), progress=False, pose=True)
    assert not (tmp_path / "d1").exists()
    # a later MediaPipe (no pose model in the wheel) is refused as well
    fake = {n: types.ModuleType(n) for n in ("mediapipe", "mediapipe.python",
                                             "mediapipe.python.solutions",
                                             "mediapipe.python.solutions.pose")}
    fake["mediapipe"].__version__ = "0.10.30"
    fake["mediapipe"].python = fake["mediapipe.python"]
    fake["mediapipe.python"].solutions = fake["mediapipe.python.solutions"]
    fake["mediapipe.python.solutions"].pose = fake["mediapipe.python.solutions.pose"]
    for n, m in fake.items():
        monkeypatch.setitem(sys.modules, n, m)
    with pytest.raises(AngieInputError, match=r"not 0\.10\.30.*pip install mediapipe==0\.10\.21"):
        D.prepare(str(src), str(tmp_path / "d2"), mini_cfg(), progress=False, pose=True)
    assert not (tmp_path / "d2").exists()


def test_the_signature_changes_with_pose_except_for_footage_with_its_own_joints(clip, tmp_path):
    _, src, _ = clip
    from helpers import mini_cfg
    cfg = mini_cfg()
    video = D.Source("video", str(src / "a.mp4"), "a", "src")
    assert D._signature(video, cfg, None, 25.0, True) != D._signature(video, cfg, None, 25.0, False)
    folder = tmp_path / "syn"
    (folder / "frames").mkdir(parents=True)
    (folder / "frames" / "0001.png").write_bytes(b"")
    (folder / "audio.wav").write_bytes(b"")
    (folder / "meta.json").write_text('{"fps": 25, "joints_2d": [[[0, 0]]]}')
    syn = D.Source("frames", str(folder), "syn", "x", str(folder / "audio.wav"))
    assert D._signature(syn, cfg, None, 25.0, True) == D._signature(syn, cfg, None, 25.0, False)
    (folder / "meta.json").write_text('{"fps": 25}')
    assert D._signature(syn, cfg, None, 25.0, True) != D._signature(syn, cfg, None, 25.0, False)


def test_train_speaker_passes_the_part_prior_to_train(tmp_path):
    from core.config import load_config
    cfg = load_config("tiny")
    base = ["--src", str(tmp_path), "--run", str(tmp_path / "r"), "--model-out", str(tmp_path / "m.safetensors")]
    a = S._parser().parse_args(base + ["--part-prior", "10", "--pose"])
    assert a.pose and S._train_args(a, "c.json", "d", "o", cfg).part_prior == 10.0
    a = S._parser().parse_args(base)
    assert not a.pose and a.part_prior == "auto"
    assert S._train_args(a, "c.json", "d", "o", cfg).part_prior == 0.0
    assert S._train_args(a, "c.json", "d", "o", cfg, prior=30.0).part_prior == 30.0
    with pytest.raises(SystemExit):
        S._parser().parse_args(base + ["--part-prior", "strong"])


def test_a_fine_tune_with_the_part_prior_trains_the_shorter_stage_1(tmp_path):
    """Small's recipe: 2500 stage-1 steps, but 1000 in a fine-tune that keeps the part
    prior (the measured TP recipe); from scratch or without the prior the full schedule;
    --steps-motion wins over both; the other stages never change."""
    from core.config import load_config
    cfg = load_config("small")
    base = ["--src", str(tmp_path), "--run", str(tmp_path / "r"), "--model-out", str(tmp_path / "m.safetensors")]
    init = base + ["--init-from", "B.safetensors"]
    steps = lambda argv, prior: (lambda t: (t.steps_motion, t.steps_vq, t.steps_gpt))(   # noqa: E731
        S._train_args(S._parser().parse_args(argv), "c.json", "d", "o", cfg, prior))
    assert steps(init, 30.0) == (1000, 3000, 1500)
    assert steps(init, 0.0) == (2500, 3000, 1500)
    assert steps(base, 30.0) == (2500, 3000, 1500)
    assert steps(init + ["--steps-motion", "700"], 30.0) == (700, 3000, 1500)
    assert steps(init + ["--part-prior", "30"], None) == (1000, 3000, 1500)


def test_auto_part_prior_keeps_the_init_models_where_every_video_has_joints(tmp_path):
    """A fine-tune continues its model's objective: the init model's prior weight when
    every video has joints; off (with a note naming --pose) when one lacks them, from
    scratch, or for a model trained without one; a number is taken as given."""
    import json

    import torch
    from safetensors.torch import save_file
    t = {"w": torch.zeros(2)}
    with_prior, free = str(tmp_path / "p.safetensors"), str(tmp_path / "f.safetensors")
    save_file(t, with_prior, metadata={"part_prior": json.dumps({"weight": 30.0, "steps": 0})})
    save_file(t, free, metadata={"format": "angie"})
    joints, plain = {"joints": 1}, {"name": "talk.mp4"}
    w, note = S.part_prior_of("auto", with_prior, [joints, joints])
    assert w == 30.0 and "stay body parts" in note
    w, note = S.part_prior_of("auto", with_prior, [joints, plain])
    assert w == 0.0 and "1 of 2" in note and "--pose" in note and "lose their part names" in note
    assert S.part_prior_of("auto", free, [joints]) == (0.0, "")
    assert S.part_prior_of("auto", None, [joints]) == (0.0, "")
    assert S.part_prior_of(0.0, with_prior, [joints]) == (0.0, "")
    assert S.part_prior_of(5.0, free, [plain]) == (5.0, "")


def test_a_motion_stage_of_another_part_prior_is_not_reused(tmp_path):
    """A second train-speaker run that adds or drops --part-prior must not skip the motion
    stage as done (same steps, same init), which would keep the other prior."""
    import json

    import torch
    from safetensors.torch import save_file
    t = {"w": torch.zeros(2)}
    with_prior, free = str(tmp_path / "p.safetensors"), str(tmp_path / "f.safetensors")
    save_file(t, with_prior, metadata={"part_prior": json.dumps({"weight": 10.0, "steps": 0})})
    save_file(t, free, metadata={"trained_steps": "2"})
    assert S._same_prior(with_prior, "motion", 10.0) and not S._same_prior(with_prior, "motion", 0.0)
    assert S._same_prior(free, "motion", 0.0) and not S._same_prior(free, "motion", 10.0)
    assert not S._same_prior(with_prior, "motion", 5.0)
    assert S._same_prior(free, "vq", 10.0)                 # only the motion stage has a prior
