"""The frame-space measures: the pose extractor (core/lab/pose.py), the region keypoint
regression and the gesture amplitude (core/lab/metrics.py)."""
import numpy as np
import pytest
import torch

from core.lab import metrics as Mx
from core.lab import pose as P
from core.lab import synth


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def _clip(seed, look, seconds=3.0, size=64):
    _, frames, meta = synth.render_clip(seed % 2, seed, seconds, 25, size, look=look)
    return frames, (np.asarray(meta["joints_2d"]) / size).astype(np.float32)


def test_pose_extractor_learns_and_round_trips(tmp_path):
    """A few hundred steps on three short clips: on a held-out clip of another seed the
    mean joint error is well below the mean-pose baseline (always answering the training
    set's mean pose); the file gives back the same joints."""
    train = [_clip(s, lk) for s, lk in ((1, "amber_blue_stripes"), (2, "umber_red"),
                                        (3, "deep_grey"))]
    fr_te, j_te = _clip(11, "amber_blue_stripes")
    mean_pose = np.concatenate([j for _, j in train]).mean(0, keepdims=True)
    baseline = P.joint_error(np.broadcast_to(mean_pose, j_te.shape), j_te)
    net = P.train_pose([f for f, _ in train], [j for _, j in train], synth.POINTS, steps=200,
                       seed=0, batch=16, lr=3e-3, size=32, pad=8, width=8)
    err = P.joint_error(net.extract(fr_te), j_te)
    assert net.loss_history[-1] < 0.6 * net.loss_history[0]
    assert err < 0.7 * baseline, (err, baseline)
    # an untrained net of the same shape is no better than the mean pose
    torch.manual_seed(1)
    raw = P.PoseNet(synth.POINTS, 32, 8, 8)
    assert P.joint_error(raw.extract(fr_te), j_te) > err
    path = str(tmp_path / "pose.safetensors")
    from core.config import tiny
    P.save_pose(path, net, tiny(), {"trained_steps": "200"})
    back = P.load_pose(path)
    assert back.names == list(synth.POINTS) and back.size == 32
    np.testing.assert_allclose(back.extract(fr_te[:8]), net.extract(fr_te[:8]), atol=1e-6)


def test_augment_moves_the_joints_with_the_picture():
    """A bright dot at a joint stays under that joint after the random similarity, the
    mirror (left and right swapped) and the blur."""
    S, B = 32, 8
    names = ["r_wrist", "l_wrist"]
    rng = np.random.default_rng(0)
    j = torch.from_numpy(rng.uniform(0.3, 0.7, (B, 2, 2)).astype(np.float32))
    x = torch.zeros(B, 3, S, S)
    for b in range(B):
        c, r = (j[b, 0] * S).long().tolist()
        x[b, 0, r - 1:r + 1, c - 1:c + 1] = 1.0       # a red dot at r_wrist only
    xa, ja = P.augment(x, j, torch.Generator().manual_seed(3), names)
    for b in range(B):
        red = xa[b, 0] - xa[b, 1]                      # the colour order may change: use
        if red.max() < 0.3:                            # the frames whose red survived
            red = xa[b].max(0).values - xa[b].min(0).values
        r, c = np.unravel_index(int(red.argmax()), red.shape)
        d = [np.hypot(c + 0.5 - float(ja[b, k, 0]) * S, r + 0.5 - float(ja[b, k, 1]) * S)
             for k in range(2)]
        assert min(d) < 2.0, (b, d)


def test_keypoint_regression_recovers_a_linear_map_and_not_noise():
    rng = np.random.default_rng(0)
    N, J, K = 600, 13, 10
    joints = rng.uniform(0.2, 0.8, (N, J, 2))
    A = rng.normal(size=(J * 2, K * 5))
    regions = (joints.reshape(N, -1) @ A + 0.3).reshape(N, K, 5)
    regions += 1e-6 * rng.normal(size=regions.shape)
    tr, te = slice(0, 400), slice(400, N)
    good = Mx.KeypointRegression(ridge=1e-9).fit(regions[tr], joints[tr])
    assert good.error(regions[te], joints[te]) < 1e-4
    noise = rng.normal(size=regions.shape)
    bad = Mx.KeypointRegression().fit(noise[tr], joints[tr])
    spread = P.joint_error(np.broadcast_to(joints[tr].mean(0), joints[te].shape), joints[te])
    assert bad.error(noise[te], joints[te]) > 0.9 * spread > 0.1


def test_amplitude_ratio_and_pose_features():
    rng = np.random.default_rng(1)
    names = list(synth.POINTS)
    t = np.arange(96)[:, None, None]
    real = 0.5 + 0.05 * np.sin(t / 3.0 + rng.uniform(0, 6, (1, 13, 2))) + 0.0 * rng.normal(size=(96, 13, 2))
    real = np.stack([real, real[::-1]])
    assert Mx.amplitude_ratio(real, real, names) == pytest.approx(1.0)
    still = np.broadcast_to(real[:, :1], real.shape)
    assert Mx.amplitude_ratio(still, real, names) == 0.0
    wide = 0.5 + 2.0 * (real - 0.5)
    assert Mx.amplitude_ratio(wide, real, names) == pytest.approx(2.0)
    # one arm still, the other twice as fast: the mean over both wrists can read about
    # 1; each wrist's own ratio says which arm is wrong
    left, right = names.index("l_wrist"), names.index("r_wrist")
    lopsided = real.copy()
    lopsided[:, :, left] = real[:, :1, left]
    lopsided[:, :, right] = 0.5 + 2.0 * (real[:, :, right] - 0.5)
    assert Mx.amplitude_ratio(lopsided, real, names, ("l_wrist",)) == 0.0
    assert Mx.amplitude_ratio(lopsided, real, names, ("r_wrist",)) == pytest.approx(2.0)
    both = Mx.amplitude_ratio(lopsided, real, names)
    assert 0.5 < both < 1.5
    with pytest.raises(ValueError, match="no_such_joint"):
        Mx.wrist_speed(real, names, ("no_such_joint",))
    f = Mx.pose_features(real, names)
    assert f.shape == (2 * 5, 4 * 13)              # windows of 32 every 16 in 96 frames
    scale = Mx.pose_feature_scale(f)
    assert Mx.frechet_distance(f / scale, f / scale) == 0.0
    assert Mx.frechet_distance(f / scale, Mx.pose_features(still, names) / scale) > 1.0


def test_train_stage_pose_writes_the_extractor_and_refuses_footage_without_joints(
        tmp_path, synth_data):
    import json
    import os

    from helpers import mini_cfg, write_config, write_image
    import soundfile as sf
    from core.errors import AngieInputError
    from core.training import train as TR
    from core.training.data import prepare
    src = tmp_path / "src"
    for i in range(2):
        audio, frames, meta = synth.render_clip(i, 40 + i, 1.5, 25, 32)
        d = src / f"speaker_{i}" / "clip_0"
        (d / "frames").mkdir(parents=True)
        for k, img in enumerate(frames):
            write_image(str(d / "frames" / f"{k + 1:06d}.png"), img)
        sf.write(str(d / "audio.wav"), audio, 16000, subtype="PCM_16")
        with open(d / "meta.json", "w") as f:
            json.dump({"fps": 25.0, "joints_2d": np.asarray(meta["joints_2d"]).tolist(),
                       "joints_2d_names": meta["joints_2d_names"]}, f)
    data, run = str(tmp_path / "data"), str(tmp_path / "run")
    prepare(str(src), data, mini_cfg(), progress=False)
    cfg = write_config(tmp_path)
    assert TR.main(["--stage", "pose", "--config", cfg, "--data", data, "--out", run,
                    "--steps", "2", "--batch", "4", "--device", "cpu"]) == 0
    net = P.load_pose(os.path.join(run, "pose.safetensors"))
    assert net.names == list(synth.POINTS) and net.extra["trained_steps"] == "2"
    assert net.extract(np.zeros((3, 32, 32, 3), np.uint8)).shape == (3, 13, 2)
    with pytest.raises(AngieInputError, match="no training video with 2D joints"):
        TR.main(["--stage", "pose", "--config", cfg, "--data", synth_data[1],
                 "--out", str(tmp_path / "run2"), "--steps", "2"])
