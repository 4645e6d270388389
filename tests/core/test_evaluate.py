"""`python -m core eval` end to end on a random tiny model and a tiny prepared dataset."""
import json
import math
import os

import numpy as np
import pytest
import torch

from helpers import speechlike, write_image, write_wav
from core.lab import evaluate as E
from core.lab.evaluate import ROWS
from core.lab.synth_draw import POINTS


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _make_sources(root, n_videos=3, seconds=9.0, size=64, fps=25):
    """Frame folders (the synth layout) of a blob whose height follows the loudness."""
    for v in range(n_videos):
        d = os.path.join(root, f"speaker_{v % 2}", f"clip_{v}")
        os.makedirs(os.path.join(d, "frames"))
        wave = speechlike(seconds, seed=v)
        write_wav(os.path.join(d, "audio.wav"), wave)
        hop = 16000 // fps
        n = int(seconds * fps)
        env = np.array([np.abs(wave[i * hop:(i + 1) * hop]).mean() for i in range(n)])
        env = env / (env.max() + 1e-9)
        yy, xx = np.mgrid[0:size, 0:size]
        joints = []
        for i in range(n):
            cy, cx = 40 - 16 * env[i], 28 + 6 * v
            # 13 "joints" around the blob (the synth's meta.json layout, pixels)
            joints.append([[cx + 0.5 + dx, cy + 0.5 + dy] for dx, dy in
                           zip(np.linspace(-6, 6, 13), np.linspace(-3, 3, 13))])
            img = np.zeros((size, size, 3), np.uint8)
            img[..., 0] = 40 + 20 * v
            img[..., 2] = (xx * 3) % 255
            blob = (xx - cx) ** 2 + (yy - cy) ** 2 < 64
            img[blob] = (230, 190, 150)
            write_image(os.path.join(d, "frames", f"{i + 1:06d}.png"), img)
        with open(os.path.join(d, "meta.json"), "w") as f:
            json.dump({"fps": fps, "joints_2d": joints, "joints_2d_names": POINTS}, f)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from core.config import tiny
    from core.training.data import prepare
    src = str(tmp_path_factory.mktemp("src"))
    out = str(tmp_path_factory.mktemp("data"))
    _make_sources(src)
    idx = prepare(src, out, tiny(), progress=False)
    assert sum(v["split"] == "test" for v in idx["videos"]) == 1
    return out


def test_derangement_never_overlaps():
    rng = np.random.default_rng(0)
    clips = [(0, s) for s in range(0, 200, 32)] + [(1, s) for s in range(0, 100, 32)]
    for seed in range(5):
        p = E.derangement(clips, 96, np.random.default_rng(seed))
        assert sorted(p) == list(range(len(clips)))
        for i, j in enumerate(p):
            assert i != j
            assert clips[i][0] != clips[j][0] or abs(clips[i][1] - clips[j][1]) >= 96
    assert E.derangement(clips, 96, np.random.default_rng(3)) == \
        E.derangement(clips, 96, np.random.default_rng(3))
    del rng


def test_eval_end_to_end(tiny_model, dataset, tmp_path, capsys):
    from core.config import tiny
    from core.lab.pose import PoseNet, save_pose
    torch.manual_seed(2)
    pose = str(tmp_path / "pose.safetensors")
    save_pose(pose, PoseNet(POINTS, 32, 8, 8).eval(), tiny())     # untrained: the keys, not the values
    out = str(tmp_path / "eval.json")
    args = ["--model", tiny_model, "--data", dataset, "--json", out, "--seed", "1",
            "--fgd-steps", "15", "--noquant-steps", "10", "--pairs", "4", "--device", "cpu",
            "--pose", pose, "--pose-clips", "2", "--unseen-data", dataset]
    assert E.main(args) == 0
    printed = capsys.readouterr().out
    assert "| method | FGD | BC | Diversity | BC per motion beat |" in printed
    assert "reconstruction L1" in printed
    with open(out) as f:
        res = json.load(f)
    assert set(res["rows"]) == set(ROWS)
    for name, r in res["rows"].items():
        for key in ("FGD", "BC", "Diversity", "Diversity_std"):
            assert r[key] is not None and math.isfinite(r[key]), (name, key, r)
        # no motion beat in any clip (an untrained model may hold still): no precision
        assert (r["BC_motion"] is None) == (r["BC"] == 0.0), (name, r)
        assert r["BC_motion"] is None or 0 <= r["BC_motion"] <= 1
        assert r["FGD"] >= 0 and 0 <= r["BC"] <= 1 and r["Diversity"] >= 0
        assert f"| {name} |" in printed
        for key in ("FGD_pose", "BC_pose", "Diversity_pose", "amplitude_pose"):
            assert r[key] is not None and math.isfinite(r[key]), (name, key, r)
        assert r["FGD_pose"] >= 0 and 0 <= r["BC_pose"] <= 1
    assert res["rows"]["GT"]["FGD"] == 0.0
    assert res["rows"]["GT"]["FGD_pose"] == 0.0 and res["rows"]["GT"]["amplitude_pose"] == 1.0
    assert "| method (frame space) | FGD_pose |" in printed
    assert res["pose"]["clips"] == 2 and res["pose"]["GT rendered"]["FGD_pose"] >= 0
    assert res["split"] == "test" and res["clips"] >= 2
    assert res["fgd_ae"].startswith("trained on DATA's train split")
    m = res["motion"]
    assert m["frames"] == 4 and math.isfinite(m["L1"]) and math.isfinite(m["region_distance"])
    # the joints ride on the blob the regions see; 2 train videos -> the test video
    for key in ("keypoint_error", "keypoint_error_unseen_looks", "amplitude_ratio", "pose_error",
                "pose_error_unseen_looks"):
        assert m[key] is not None and m[key] >= 0, key
    assert m["amplitude_ratio"] == res["rows"]["ANGIE"]["amplitude_pose"]
    for w in ("r_wrist", "l_wrist"):      # each wrist's own, beside the mean of both
        assert m[f"amplitude_ratio_{w}"] == res["rows"]["ANGIE"][f"amplitude_pose_{w}"]
        assert res["rows"]["GT"][f"amplitude_pose_{w}"] in (1.0, None)
    assert "right wrist" in printed
    # where the amplitude goes: the ground truth rendered; no hand regions without a part prior
    assert m["gt_rendered_amplitude_ratio"] == res["pose"]["GT rendered"]["amplitude_pose"]
    assert m["hand_speed_ratio"] is None and "where the amplitude goes" in printed
    # the dataset's joints name the hands: the error near them and where they left
    assert m["hand_l1"] is not None and m["hand_l1"] >= 0 and "error near the hands" in printed
    sb = m["speed_budget"]
    assert list(sb["rows"]) == ["VQ of GT codes", "GT codes + refinement", "ANGIE w/o refinement", "ANGIE"]
    assert all(v is not None and v >= 0 for v in sb["rows"].values()), sb
    assert all(len(v) == tiny().num_regions for v in sb["per_region"].values())
    assert "region speed / GT's: VQ of GT codes" in printed
    assert m["keypoint_frames"]["split"] == "train videos -> test videos"

    # an autoencoder from a file (train.py's RUN/fgd.safetensors); the motion rows are
    # generated again with the same seed, so BC (which does not use the autoencoder)
    # is identical
    from core.checkpoint import save_checkpoint
    from core.config import tiny
    from core.models.motion_ae import MotionAutoencoder
    torch.manual_seed(5)
    ae_file = str(tmp_path / "fgd.safetensors")
    save_checkpoint(ae_file, tiny(), MotionAutoencoder(tiny()).state_for_file(), ["fgd"])
    again = E.evaluate(tiny_model, dataset, "test", seed=1, fgd_ae_path=ae_file,
                       noquant_steps=10, pairs=4, device="cpu")
    assert again["fgd_ae"] == f"file {ae_file}"
    for name in ROWS:
        assert again["rows"][name]["BC"] == res["rows"][name]["BC"], name
        assert math.isfinite(again["rows"][name]["FGD"])
    for k in ("L1", "region_distance", "keypoint_error"):
        assert again["motion"][k] == res["motion"][k]
    assert again["rows"]["ANGIE"]["FGD_pose"] is None and again["pose"]["extractor"] is None


def test_region_speed_and_the_speed_budget(tiny_model):
    """region_speed is the mean travel per frame of each region's mean; the budget's rows
    are speeds over GT's: ANGIE's rows given as GT itself read 1, GT at half the travel 0.5
    (per region too), and the VQ rows come from GT's own codes through the model."""
    from core.audio import pool_to_codes
    from core.models.angie import load_model
    model = load_model(tiny_model, stages_required=("motion", "vq", "gpt"), device="cpu")
    K, T = model.cfg.num_regions, model.cfg.clip_frames
    t = np.arange(T, dtype=np.float64)
    clip = np.zeros((T, K, 5))
    clip[:, :, 0] = 0.01 * t[:, None] * (1 + np.arange(K))         # region k: 0.01 (k + 1) a frame
    clip[:, :, 2] = 1.0
    np.testing.assert_allclose(E.region_speed(clip[None]), 0.01 * (1 + np.arange(K)), rtol=1e-9)
    rng = np.random.default_rng(0)
    gt = (clip[None].repeat(2, 0) + rng.normal(0, 0.003, (2, T, K, 5))).astype(np.float32)
    cfg = model.cfg
    mfcc = [rng.normal(0, 1, (T, cfg.audio.mfcc_window, 12)).astype(np.float32) for _ in gt]
    onset = [pool_to_codes(rng.normal(0, 1, (T, model.gpt.onset_dim)).astype(np.float32),
                           cfg.vq.downsample) for _ in gt]
    half = gt[:, :1] + 0.5 * (gt - gt[:, :1])
    sb = E.speed_budget(model, gt, mfcc, onset, {"ANGIE": list(gt), "ANGIE w/o refinement": list(half)},
                        torch.device("cpu"), ["p"] * K)
    assert sb["rows"]["ANGIE"] == pytest.approx(1.0) and sb["rows"]["ANGIE w/o refinement"] == pytest.approx(0.5)
    assert sb["per_region"]["ANGIE w/o refinement"] == pytest.approx([0.5] * K)
    assert sb["regions"] == ["p"] * K
    for name in ("VQ of GT codes", "GT codes + refinement"):
        assert sb["rows"][name] is not None and sb["rows"][name] > 0
        assert sb["rows"][name] != pytest.approx(1.0, abs=1e-3)        # decoded, not copied


def test_eval_refuses_bad_split_sizes(tiny_model, dataset):
    from core.errors import AngieInputError
    with pytest.raises(AngieInputError):
        E.evaluate(tiny_model, dataset, "train")


def test_eval_decodes_as_infer_does(tiny_model, dataset, tmp_path):
    """`--sampling sample` changes the rows the GPT writes, not the ones given codes of
    their own; it is recorded, seeded (the same run twice is the same), and bad settings
    are refused before any work."""
    from core.checkpoint import save_checkpoint
    from core.config import tiny
    from core.errors import AngieInputError
    from core.models.motion_ae import MotionAutoencoder
    torch.manual_seed(5)
    ae_file = str(tmp_path / "fgd.safetensors")
    save_checkpoint(ae_file, tiny(), MotionAutoencoder(tiny()).state_for_file(), ["fgd"])
    kw = dict(seed=1, fgd_ae_path=ae_file, noquant_steps=5, pairs=2, device="cpu")
    top1 = E.evaluate(tiny_model, dataset, "test", **kw)
    hot = {"sampling": "sample", "temperature": 3.0, "top_k": None}
    sampled = E.evaluate(tiny_model, dataset, "test", decoding=hot, **kw)
    again = E.evaluate(tiny_model, dataset, "test", decoding=hot, **kw)
    assert top1["decoding"] == {"sampling": "top1", "temperature": 1.0, "top_k": None}
    assert sampled["decoding"] == hot
    assert sampled["rows"]["ANGIE"]["FGD"] != top1["rows"]["ANGIE"]["FGD"]
    for row in ("GT", "random codes", "ANGIE w/o quantization"):
        assert sampled["rows"][row] == top1["rows"][row], row
    assert again["rows"] == sampled["rows"]
    for bad, word in (({"temperature": 0.0}, "--temperature"), ({"top_k": 0}, "--top-k"),
                      ({"sampling": "beam"}, "--sampling"), ({"beam": 4}, "beam")):
        with pytest.raises(AngieInputError, match=word):
            E.evaluate(tiny_model, "/nonexistent", "test", decoding=bad)
