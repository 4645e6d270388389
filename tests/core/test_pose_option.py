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
    t = S._train_args(a, "c.json", "d", "o", cfg, {"part_prior": 30.0, "part_heatmap": 1.0,
                                                   "occlusion_target": 1.0, "color_jitter": 0.1})
    assert (t.part_prior, t.part_heatmap, t.part_mask, t.occlusion_target, t.color_jitter) == \
        (30.0, 1.0, 0.0, 1.0, 0.1)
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
    steps = lambda argv, w: (lambda t: (t.steps_motion, t.steps_vq, t.steps_gpt))(   # noqa: E731
        S._train_args(S._parser().parse_args(argv), "c.json", "d", "o", cfg,
                      None if w is None else ({"part_prior": w} if w else {})))
    assert steps(init, 30.0) == (1000, 3000, 1500)
    assert steps(init, 0.0) == (2500, 3000, 1500)
    assert steps(base, 30.0) == (2500, 3000, 1500)
    assert steps(init + ["--steps-motion", "700"], 30.0) == (700, 3000, 1500)
    assert steps(init + ["--part-prior", "30"], None) == (1000, 3000, 1500)


def test_auto_part_prior_keeps_the_init_models_objective_where_every_video_has_joints(tmp_path):
    """A fine-tune continues its model's stage-1 objective: the init model's prior weight,
    heatmap and mask terms and its other stage-1 terms (header motion_terms) when every
    video has joints; nothing (with a note naming --pose) when one lacks them, from scratch,
    or for a model trained without a prior; a number is the prior's weight alone."""
    import json

    import torch
    from safetensors.torch import save_file
    t = {"w": torch.zeros(2)}
    with_prior, free = str(tmp_path / "p.safetensors"), str(tmp_path / "f.safetensors")
    full, old = str(tmp_path / "full.safetensors"), str(tmp_path / "old.safetensors")
    save_file(t, with_prior, metadata={"part_prior": json.dumps({"weight": 30.0, "steps": 0})})
    save_file(t, full, metadata={"part_prior": json.dumps({"weight": 30.0, "steps": 0, "heatmap": 1.0,
                                                            "mask": 1.0}),
                                 "motion_terms": json.dumps({"occlusion_target": 1.0, "color_jitter": 0.1,
                                                             "unknown_term": 3.0, "warp_l1": "x"})})
    save_file(t, old, metadata={"part_prior": json.dumps({"weight": 30.0, "steps": 0}),
                                "motion_terms": "not json"})
    save_file(t, free, metadata={"format": "angie", "motion_terms": json.dumps({"occlusion_target": 1.0})})
    joints, plain = {"joints": 1}, {"name": "talk.mp4"}
    o, note = S.motion_objective_of("auto", with_prior, [joints, joints])
    assert o == {"part_prior": 30.0} and "stay body parts" in note
    o, note = S.motion_objective_of("auto", full, [joints])
    assert o == {"part_prior": 30.0, "part_heatmap": 1.0, "part_mask": 1.0, "occlusion_target": 1.0,
                 "color_jitter": 0.1}, o                   # a term train does not know is not passed
    assert "occlusion target 1" in note and "full.safetensors" in note
    o, note = S.motion_objective_of("auto", full, [joints, plain])
    assert o == {} and "1 of 2" in note and "--pose" in note and "lose their part names" in note
    assert S.motion_objective_of("auto", old, [joints])[0] == {"part_prior": 30.0}   # unreadable terms: none
    assert S.motion_objective_of("auto", free, [joints]) == ({}, "")
    assert S.motion_objective_of("auto", None, [joints]) == ({}, "")
    assert S.motion_objective_of(0.0, full, [joints]) == ({}, "")
    assert S.motion_objective_of(5.0, free, [plain]) == ({"part_prior": 5.0}, "")
    shipped, _ = S.motion_objective_of("auto", os.path.join(ROOT, "samples", "models", "angie-small.safetensors"),
                                       [joints])
    assert shipped == {"part_prior": 30.0, "part_heatmap": 1.0, "part_mask": 1.0, "occlusion_target": 1.0,
                       "color_jitter": 0.1, "hand_l1": 30.0}


def test_a_motion_stage_of_another_part_prior_is_not_reused(tmp_path):
    """A second train-speaker run that adds or drops --part-prior, or meets an init model of
    other stage-1 terms, must not skip the motion stage as done (same steps, same init),
    which would keep the other objective."""
    import json

    import torch
    from safetensors.torch import save_file
    t = {"w": torch.zeros(2)}
    with_prior, free = str(tmp_path / "p.safetensors"), str(tmp_path / "f.safetensors")
    full = str(tmp_path / "full.safetensors")
    save_file(t, with_prior, metadata={"part_prior": json.dumps({"weight": 10.0, "steps": 0})})
    save_file(t, free, metadata={"trained_steps": "2"})
    save_file(t, full, metadata={"part_prior": json.dumps({"weight": 10.0, "steps": 0, "heatmap": 1.0}),
                                 "motion_terms": json.dumps({"occlusion_target": 1.0})})
    w10, w0 = {"part_prior": 10.0}, {}
    assert S._same_objective(with_prior, "motion", w10) and not S._same_objective(with_prior, "motion", w0)
    assert S._same_objective(free, "motion", w0) and not S._same_objective(free, "motion", w10)
    assert not S._same_objective(with_prior, "motion", {"part_prior": 5.0})
    whole = {"part_prior": 10.0, "part_heatmap": 1.0, "occlusion_target": 1.0}
    assert S._same_objective(full, "motion", whole) and not S._same_objective(full, "motion", w10)
    assert not S._same_objective(with_prior, "motion", whole)
    assert not S._same_objective(full, "motion", {**whole, "color_jitter": 0.1})
    assert S._same_objective(free, "vq", w10)             # only the motion stage has a prior
