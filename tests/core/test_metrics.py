"""The metrics: Frechet distance, beat consistency, diversity, the motion autoencoder."""
import numpy as np
import pytest
import torch

from core.lab import metrics as M
from core.config import tiny
from core.models.motion_ae import MotionAutoencoder, load_from_file


# ------------------------------------------------------------------------------ FGD

def test_frechet_zero_for_identical_sets():
    rng = np.random.default_rng(0)
    a = rng.standard_normal((200, 16))
    assert M.frechet_distance(a, a) == pytest.approx(0.0, abs=1e-8)
    b = a[rng.permutation(200)]          # the same set in another order
    assert M.frechet_distance(a, b) == pytest.approx(0.0, abs=1e-8)


def test_frechet_mean_shift_adds_its_square():
    rng = np.random.default_rng(1)
    a = rng.standard_normal((300, 8)) @ rng.standard_normal((8, 8))
    shift = np.array([0.5, -1.0, 2.0, 0.0, 0.0, 0.25, 0.0, 3.0])
    d = M.frechet_distance(a, a + shift)                 # equal covariances exactly
    assert d == pytest.approx(float((shift ** 2).sum()), rel=1e-9, abs=1e-8)


def test_frechet_symmetric_and_positive():
    rng = np.random.default_rng(2)
    a = rng.standard_normal((100, 10))
    b = 1.5 * rng.standard_normal((80, 10)) + 0.3
    dab, dba = M.frechet_distance(a, b), M.frechet_distance(b, a)
    assert dab > 0 and dab == pytest.approx(dba, rel=1e-9)
    # 1D closed form: (m1 - m2)^2 + (s1 - s2)^2
    x = rng.standard_normal((500, 1))
    y = 3.0 * x + 2.0
    assert M.frechet_distance(x, y) == pytest.approx(
        (2.0 + 2.0 * x.mean()) ** 2 + (2.0 * x.std(ddof=1)) ** 2, rel=1e-9)


def test_frechet_fewer_samples_than_dimensions():
    rng = np.random.default_rng(3)
    a = rng.standard_normal((5, 32))
    b = rng.standard_normal((7, 32)) + 1.0
    d = M.frechet_distance(a, b)
    assert np.isfinite(d) and d > 0
    assert M.frechet_distance(a, a) == pytest.approx(0.0, abs=1e-8)
    assert M.frechet_distance(a, b) == pytest.approx(M.frechet_distance(b, a), rel=1e-7)
    with pytest.raises(ValueError):
        M.frechet_distance(a[:1], b)
    with pytest.raises(ValueError):
        M.frechet_distance(a, b[:, :3])


# ------------------------------------------------------------------------------- BC

def _beat_motion(beat_frames, T=200, K=3, fps=25):
    """Speed 1 - cos between beats: zero speed exactly at the beat frames."""
    t = np.arange(T, dtype=np.float64)
    phase = np.zeros(T)
    b = [0] + list(beat_frames) + [T + 30]
    for s, e in zip(b[:-1], b[1:]):
        sel = (t >= s) & (t < e)
        phase[sel] = (t[sel] - s) / (e - s)
    # x(t) has speed proportional to 1 - cos(2 pi phase): minima at the beats
    speed = 1.0 - np.cos(2 * np.pi * phase)
    x = np.cumsum(speed) * 0.002
    m = np.zeros((T, K, 5))
    for k in range(K):
        m[:, k, 0] = x * (1 + 0.1 * k)
        m[:, k, 1] = -0.5 * x
    m[:, :, 2] = 0.2
    m[:, :, 4] = 0.2
    return m


def test_motion_beats_at_known_speed_minima():
    beats = [20, 45, 75, 100, 130, 160]
    m = _beat_motion(beats)
    found = np.round(M.motion_beats(m, fps=25) * 25).astype(int)
    assert len(found) == len(beats)
    assert np.all(np.abs(found - np.array(beats)) <= 1)


def test_still_motion_has_no_beats():
    m = np.zeros((100, 4, 5))
    assert M.motion_beats(m, 25).size == 0
    assert M.beat_consistency([1.0, 2.0], m, 25) == 0.0
    assert np.isnan(M.beat_consistency([], m, 25))


def test_bc_high_on_beat_low_when_shifted():
    fps = 25
    beats = [20, 45, 75, 100, 130, 160]
    m = _beat_motion(beats)
    audio = np.array(beats) / fps
    bc = M.beat_consistency(audio, m, fps)
    assert bc > 0.95
    bc_shift = M.beat_consistency(audio + 0.5, m, fps)
    assert bc_shift < 0.1
    # averaged over clips, clips without audio beats skipped
    assert M.mean_bc([audio, []], [m, m], fps) == pytest.approx(bc)


def test_bc_rewards_extra_motion_beats_beat_precision_does_not():
    """Motion beats at every audio onset plus as many again halfway between: the paper's
    BC (over audio onsets) stays high, BC per motion beat halves; a still clip has no
    motion beats and does not count."""
    fps = 25
    beats = [20, 50, 80, 110, 140, 170]
    audio = np.array(beats) / fps
    exact = _beat_motion(beats)
    extra = _beat_motion(sorted(beats + [b + 15 for b in beats[:-1]]))
    assert M.beat_consistency(audio, extra, fps) > 0.9
    assert M.beat_precision(audio, exact, fps) > 0.95
    p = M.beat_precision(audio, extra, fps)
    assert 0.45 < p < 0.65
    assert np.isnan(M.beat_precision(audio, np.zeros((200, 4, 5)), fps))
    assert np.isnan(M.beat_precision([], exact, fps))
    assert M.mean_beat_precision([audio, audio], [exact, np.zeros((200, 4, 5))], fps) \
        == pytest.approx(M.beat_precision(audio, exact, fps))


# ------------------------------------------------------------------------ diversity

def _clips(n, T, K, seed=0):
    rng = np.random.default_rng(seed)
    steps = 0.01 * rng.standard_normal((n, T, K, 5))
    return np.cumsum(steps, axis=1).astype(np.float32)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Small networks train faster on one thread, above all on a busy machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def small_cfg():
    import dataclasses
    return dataclasses.replace(tiny(), clip_frames=32, clip_stride=16)


def test_diversity_zero_for_identical_and_reproducible(small_cfg):
    torch.manual_seed(0)
    ae = MotionAutoencoder(small_cfg).eval()
    K = small_cfg.num_regions
    one = _clips(1, 32, K)
    same = np.repeat(one, 6, axis=0)
    mean, std = M.diversity(ae, same)
    # float32 convolutions may differ in the last bits between batch rows
    assert mean == pytest.approx(0.0, abs=1e-6) and std == pytest.approx(0.0, abs=1e-6)
    clips = _clips(12, 32, K, seed=1)
    d1 = M.diversity(ae, clips, pairs=100, seeds=5, seed=3)
    d2 = M.diversity(ae, clips, pairs=100, seeds=5, seed=3)
    assert d1 == d2 and d1[0] > 0 and d1[1] >= 0
    assert M.diversity(ae, clips, pairs=100, seeds=5, seed=4) != d1


def _smooth_motions(n, T, K, seed=0):
    """Low-rank motion: two slow sinusoids of random phase per clip, mixed into the
    5K channels by one fixed matrix (regions move together, as a body does)."""
    rng = np.random.default_rng(seed)
    mix = 0.05 * rng.standard_normal((2, K * 5))
    t = np.arange(T)[None, :, None] / 25.0
    src = np.concatenate([np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi, (n, 1, 1)))
                          for f in (0.6, 1.4)], axis=2)          # (n, T, 2)
    return list((src @ mix).reshape(n, T, K, 5).astype(np.float32))


def test_motion_ae_trains_and_features_shape(small_cfg):
    K = small_cfg.num_regions
    motions = _smooth_motions(4, 120, K, seed=2)
    seen = []
    ae = M.train_motion_ae(motions, small_cfg, steps=50, seed=0,
                           progress=lambda s, n, loss: seen.append((s, n)), batch_size=8)
    assert seen[-1] == (50, 50)
    h = ae.loss_history
    assert np.mean(h[-10:]) < 0.8 * np.mean(h[:5])
    f = M.ae_features(ae, M.cut_clips(motions, 32, 16))
    assert f.shape == (4 * 6, ae.latent_dim) and np.isfinite(f).all()
    # the same seed gives the same network, another seed another one
    a = M.train_motion_ae(motions, small_cfg, steps=5, seed=3, batch_size=8)
    b = M.train_motion_ae(motions, small_cfg, steps=5, seed=3, batch_size=8)
    c = M.train_motion_ae(motions, small_cfg, steps=5, seed=4, batch_size=8)
    assert a.loss_history == b.loss_history and a.loss_history != c.loss_history
    x = torch.from_numpy(M.cut_clips(motions, 32, 16))
    assert torch.equal(a.features(x), b.features(x))
    # position irrelevant: a constant offset does not change the features
    clip = torch.from_numpy(M.cut_clips(motions, 32, 16)[:3])
    assert torch.allclose(ae.features(clip), ae.features(clip + 0.3), atol=1e-5)
    # FGD of a set against itself is 0, against shuffled-time motion it is larger
    real = M.cut_clips(motions, 32, 8)
    assert M.fgd(ae, real, real) == pytest.approx(0.0, abs=1e-5)   # float32 features
    assert M.fgd(ae, real, real * 3.0) > 0


def test_motion_ae_round_trip_through_file(small_cfg, tmp_path):
    from safetensors.torch import save_file
    torch.manual_seed(1)
    ae = MotionAutoencoder(small_cfg).eval()
    ae.scale.fill_(0.5)
    path = tmp_path / "m.safetensors"
    save_file({**ae.state_for_file(), "other.weight": torch.zeros(2)}, str(path))
    back = load_from_file(path, small_cfg)
    x = torch.from_numpy(_clips(2, 32, small_cfg.num_regions))
    assert torch.equal(back.features(x), ae.features(x))
    save_file({"other.weight": torch.zeros(2)}, str(path))
    assert load_from_file(path, small_cfg) is None


def test_paired_bootstrap_separates_a_real_difference_and_not_noise():
    """A shift of 0.5 between paired units with unit noise: the interval holds 0.5 and
    excludes 0; two rows of the same noise: the interval holds 0."""
    rng = np.random.default_rng(1)
    a = rng.normal(0, 1, 60)
    b = a - 0.5 + rng.normal(0, 0.3, 60)
    r = M.paired_bootstrap(lambda i: (a[i] - b[i]).mean(), 60, reps=500, seed=0)
    assert r["low"] < 0.5 < r["high"] and r["excludes_zero"] and r["reps"] == 500
    c = a + rng.normal(0, 0.3, 60)
    r0 = M.paired_bootstrap(lambda i: (a[i] - c[i]).mean(), 60, reps=500, seed=0)
    assert r0["low"] < 0 < r0["high"] and not r0["excludes_zero"]
    with pytest.raises(ValueError):
        M.paired_bootstrap(lambda i: 0.0, 1)


def test_pose_intervals_pair_the_clips_of_fgd_and_bc():
    """pose_intervals: a row whose joints sit off the real ones has a larger FGD_pose than
    a row near them, and the interval of that difference excludes 0; BC differences come
    from the same clips."""
    from core.lab.evaluate import pose_intervals
    rng = np.random.default_rng(0)
    names = ["neck", "r_wrist", "l_wrist"]
    real = rng.uniform(0.3, 0.7, (30, 64, 3, 2))
    near = real + rng.normal(0, 0.002, real.shape)
    far = real + 0.05 + rng.normal(0, 0.02, real.shape)
    real_f = M.pose_features(real, names)
    scale = M.pose_feature_scale(real_f)
    feats = {"ANGIE": M.pose_features(near, names) / scale,
             "random codes": M.pose_features(far, names) / scale}
    bc = {"ANGIE": np.full(30, 0.8), "random codes": np.full(30, 0.6)}
    iv = pose_intervals(real_f / scale, feats, bc, 30, seed=0, reps=200)
    f = iv["FGD_pose: ANGIE - random codes"]
    assert f["value"] < 0 and f["high"] < 0 and f["excludes_zero"]
    b = iv["BC_pose: ANGIE - random codes"]
    assert abs(b["value"] - 0.2) < 1e-9 and b["excludes_zero"]
    assert "FGD_pose: ANGIE - mismatched audio" not in iv       # rows not rendered are left out
