"""The paper's metrics, on region trajectories and on 2D joints (no bpy; torch and numpy).

Details: docs/ARCHITECTURE.md, "core/lab/metrics.py".
"""
from __future__ import annotations

import math
from typing import Callable, Iterable, Sequence

import numpy as np
import torch

#: HA2G's minimum drop (on a normalised speed) for a local minimum to be a beat
BEAT_DROP = 0.03
#: sigma (frames) of a Gaussian smoothing the speed before the minima are searched; 0 = none
SPEED_SMOOTH_FRAMES = 0.0
#: below this maximum speed (grid units per frame, about 1/300 px at 64 px) a clip is still
MIN_SPEED = 1e-5
#: BC's sigma, seconds
BC_SIGMA = 0.1


# ------------------------------------------------------------------------------- FGD

def _psd_sqrt(s: np.ndarray) -> np.ndarray:
    w, v = np.linalg.eigh(0.5 * (s + s.T))
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(feat_a, feat_b) -> float:
    """Frechet distance between Gaussians fitted to feature sets (N, D) and (M, D)."""
    a = np.asarray(feat_a, np.float64)
    b = np.asarray(feat_b, np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise ValueError(f"features must be (N, D) and (M, D); got {a.shape} and {b.shape}")
    if a.shape[0] < 2 or b.shape[0] < 2:
        raise ValueError(f"the Frechet distance needs at least 2 samples per set; got "
                         f"{a.shape[0]} and {b.shape[0]}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("features contain NaN or inf")
    m1, m2 = a.mean(0), b.mean(0)
    s1 = np.cov(a, rowvar=False).reshape(a.shape[1], a.shape[1])
    s2 = np.cov(b, rowvar=False).reshape(b.shape[1], b.shape[1])
    r1 = _psd_sqrt(s1)
    mid = r1 @ s2 @ r1
    w = np.linalg.eigvalsh(0.5 * (mid + mid.T))
    tr_covmean = float(np.sqrt(np.clip(w, 0.0, None)).sum())
    d = float(((m1 - m2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean)
    # rounding can leave a tiny negative number for (near) identical sets
    scale = float(np.trace(s1) + np.trace(s2) + ((m1 - m2) ** 2).sum())
    return 0.0 if d < 1e-10 * max(scale, 1.0) else d


# ----------------------------------------------------------------- motion autoencoder

def _as_clips(clips) -> torch.Tensor:
    """list of (T, K, 5) or an array (N, T, K, 5) -> float32 tensor (N, T, K, 5)."""
    if isinstance(clips, torch.Tensor):
        x = clips.detach().float().cpu()
    elif isinstance(clips, np.ndarray):
        x = torch.from_numpy(np.ascontiguousarray(clips, np.float32))
    else:
        x = torch.stack([torch.as_tensor(np.asarray(c, np.float32)) for c in clips])
    if x.dim() != 4 or x.shape[-1] != 5:
        raise ValueError(f"clips must be (N, T, K, 5); got {tuple(x.shape)}")
    return x


def cut_clips(motions: Sequence[np.ndarray], T: int, stride: int) -> np.ndarray:
    """Clips of T frames with the given stride from motions (T_i, K, 5) -> (N, T, K, 5);
    motions shorter than T give nothing."""
    out = []
    for m in motions:
        m = np.asarray(m, np.float32)
        for s in range(0, m.shape[0] - T + 1, stride):
            out.append(m[s:s + T])
    if not out:
        raise ValueError(f"no motion is at least {T} frames long")
    return np.stack(out)


def train_motion_ae(motions: Sequence[np.ndarray], cfg, steps: int = 2000, seed: int = 0,
                    progress: Callable | None = None, batch_size: int = 32, lr: float = 1e-3,
                    device="cpu"):
    """Train a `MotionAutoencoder` on clips of cfg.clip_frames frames cut at random
    (seeded) offsets from real motions (T_i, K, 5); reconstruction L1 with Adam.

    The per-channel scale is the standard deviation (floored) of the relative motion of
    clips cut with stride cfg.clip_stride.  `progress(step, steps, loss)` is called
    every step.  Returns the autoencoder in eval mode; its `loss_history` lists the
    loss of every step.  Deterministic for a seed; the global RNG is left untouched."""
    from ..models.motion_ae import SCALE_FLOOR, MotionAutoencoder
    T = cfg.clip_frames
    motions = [np.asarray(m, np.float32) for m in motions if np.asarray(m).shape[0] >= T]
    if not motions:
        raise ValueError(f"no real motion is at least {T} frames long; the motion "
                         "autoencoder needs clips of clip_frames frames")
    K = cfg.num_regions
    for m in motions:
        if m.shape[1:] != (K, 5):
            raise ValueError(f"motion must be (T, {K}, 5); got {m.shape}")
    ref = cut_clips(motions, T, max(1, cfg.clip_stride))
    rel = (ref - ref[:, :1]).reshape(-1, 5 * K)
    scale = np.maximum(rel.std(axis=0), SCALE_FLOOR).astype(np.float32)

    lengths = np.array([m.shape[0] - T + 1 for m in motions], np.int64)
    weights = lengths / lengths.sum()
    rng = np.random.default_rng(seed)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        ae = MotionAutoencoder(cfg)
    ae.scale.copy_(torch.from_numpy(scale))
    ae.to(device).train()
    opt = torch.optim.Adam(ae.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps), eta_min=lr * 0.05)
    history = []
    for step in range(1, steps + 1):
        vids = rng.choice(len(motions), size=batch_size, p=weights)
        starts = [int(rng.integers(0, lengths[v])) for v in vids]
        x = torch.from_numpy(np.stack([motions[v][s:s + T] for v, s in zip(vids, starts)])).to(device)
        loss = ae.loss(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        history.append(float(loss.detach()))
        if progress is not None:
            progress(step, steps, history[-1])
    ae.eval().cpu()
    ae.loss_history = history
    return ae


@torch.no_grad()
def ae_features(ae, clips, batch: int = 64) -> np.ndarray:
    """Autoencoder features (N, D) float64 of clips (N, T, K, 5)."""
    x = _as_clips(clips)
    dev = ae.scale.device
    was = ae.training
    ae.eval()
    out = [ae.features(x[i:i + batch].to(dev)).double().cpu() for i in range(0, x.shape[0], batch)]
    ae.train(was)
    return torch.cat(out).numpy()


def fgd(ae, real_clips, gen_clips) -> float:
    """FGD: Frechet distance between autoencoder features of real and generated clips."""
    return frechet_distance(ae_features(ae, real_clips), ae_features(ae, gen_clips))


def diversity(ae, gen_clips, pairs: int = 400, seeds: int = 5, seed: int = 0
              ) -> tuple[float, float]:
    """(mean, std over `seeds` seeds) of the mean L1 distance between the features of
    `pairs` random pairs of distinct clips (seed s uses numpy seed `seed + s`)."""
    return diversity_of_features(ae_features(ae, gen_clips), pairs, seeds, seed)


def diversity_of_features(f: np.ndarray, pairs: int = 400, seeds: int = 5, seed: int = 0
                          ) -> tuple[float, float]:
    f = np.asarray(f, np.float64)
    n = f.shape[0]
    if n < 2:
        raise ValueError(f"diversity needs at least 2 clips; got {n}")
    means = []
    for s in range(seeds):
        rng = np.random.default_rng(seed + s)
        i = rng.integers(0, n, pairs)
        j = (i + rng.integers(1, n, pairs)) % n          # uniform over the others
        means.append(float(np.abs(f[i] - f[j]).sum(axis=1).mean()))
    return float(np.mean(means)), float(np.std(means))


# ---------------------------------------------------------------------------- BC

def motion_speed(motion) -> np.ndarray:
    """Mean over regions of |d mu| per frame, (T,), central differences (one-sided at
    the ends), grid units per frame."""
    m = np.asarray(motion, np.float64)
    if m.ndim != 3 or m.shape[-1] < 2:
        raise ValueError(f"motion must be (T, K, 5) or (T, K, 2); got {m.shape}")
    mu = m[..., :2]
    if mu.shape[0] < 2:
        return np.zeros(mu.shape[0])
    v = np.gradient(mu, axis=0)
    return np.linalg.norm(v, axis=-1).mean(axis=1)


def motion_beats(motion, fps: float, drop: float = BEAT_DROP,
                 smooth: float = SPEED_SMOOTH_FRAMES, min_speed: float = MIN_SPEED) -> np.ndarray:
    """Motion beat times in seconds (frame index / fps): prominent local minima of the
    smoothed, max-normalised region speed (see the module docstring)."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.signal import find_peaks
    s = motion_speed(motion)
    if s.size < 3:
        return np.zeros(0)
    if smooth and smooth > 0:
        s = gaussian_filter1d(s, smooth, mode="nearest")
    top = float(s.max())
    if not top >= min_speed:
        return np.zeros(0)
    idx, _ = find_peaks(-(s / top), prominence=drop)
    return idx.astype(np.float64) / float(fps)


def _clip_beats(audio_beat_times_s, motion, fps: float, drop: float):
    """(audio beats inside [0, T / fps), motion beats of `motion`), both in seconds."""
    T = np.asarray(motion).shape[0]
    a = np.asarray(audio_beat_times_s, np.float64).reshape(-1)
    return a[(a >= 0) & (a < T / float(fps))], motion_beats(motion, fps, drop)


def _nearest_score(x: np.ndarray, y: np.ndarray, sigma: float) -> float:
    """Mean over x of exp(-min_y (x - y)^2 / (2 sigma^2))."""
    d2 = ((x[:, None] - y[None, :]) ** 2).min(axis=1)
    return float(np.exp(-d2 / (2.0 * sigma * sigma)).mean())


def _mean_finite(values) -> float:
    v = [x for x in values if math.isfinite(x)]
    return float(np.mean(v)) if v else float("nan")


def beat_consistency(audio_beat_times_s, motion, fps: float, sigma: float = BC_SIGMA,
                     drop: float = BEAT_DROP) -> float:
    """BC of one clip: audio beats (seconds from the clip's first frame; those outside
    [0, T / fps) are ignored) against the motion beats of `motion` (T, K, 5)."""
    a, m = _clip_beats(audio_beat_times_s, motion, fps, drop)
    if a.size == 0:
        return float("nan")
    if m.size == 0:
        return 0.0
    return _nearest_score(a, m, sigma)


def beat_precision(audio_beat_times_s, motion, fps: float, sigma: float = BC_SIGMA,
                   drop: float = BEAT_DROP) -> float:
    """BC per motion beat of one clip (see the module docstring): mean over the motion
    beats of `motion` (T, K, 5) of exp(-min_a (m - a)^2 / (2 sigma^2)) over the audio
    beats a inside [0, T / fps); NaN when the clip has no motion beat or no audio beat."""
    a, m = _clip_beats(audio_beat_times_s, motion, fps, drop)
    if a.size == 0 or m.size == 0:
        return float("nan")
    return _nearest_score(m, a, sigma)


def mean_beat_precision(audio_beats: Iterable, motions: Iterable, fps: float,
                        sigma: float = BC_SIGMA) -> float:
    """Mean `beat_precision` over clips (clips where it is NaN are skipped)."""
    return _mean_finite(beat_precision(a, m, fps, sigma) for a, m in zip(audio_beats, motions))


BOOTSTRAP_REPS = 1000


def paired_bootstrap(stat, n: int, reps: int = BOOTSTRAP_REPS, seed: int = 0,
                     level: float = 0.95) -> dict:
    """Percentile interval of a paired difference over units (clips): `stat(idx)` is the
    difference of two rows computed on the units idx (the same resample for both rows,
    which pairs them), over `reps` resamples of the n units with replacement.
    -> {"value" (all units), "low", "high", "level", "reps", "excludes_zero"}."""
    if n < 2:
        raise ValueError(f"a bootstrap over units needs at least 2; got {n}")
    rng = np.random.default_rng(seed)
    value = float(stat(np.arange(n)))
    draws = []
    for _ in range(int(reps)):
        d = float(stat(rng.integers(0, n, size=n)))
        if math.isfinite(d):
            draws.append(d)
    if not draws:
        return {"value": value, "low": None, "high": None, "level": level, "reps": 0,
                "excludes_zero": None}
    lo, hi = np.quantile(draws, [(1 - level) / 2, 1 - (1 - level) / 2])
    return {"value": value, "low": float(lo), "high": float(hi), "level": level,
            "reps": len(draws), "excludes_zero": bool(lo > 0 or hi < 0)}


def mean_bc(audio_beats: Iterable, motions: Iterable, fps: float, sigma: float = BC_SIGMA) -> float:
    """Mean BC over clips (clips without audio beats are skipped; NaN when all are)."""
    return _mean_finite(beat_consistency(a, m, fps, sigma) for a, m in zip(audio_beats, motions))


# ------------------------------------------------------------------------- stage 1

@torch.no_grad()
def reconstruct(model, source: torch.Tensor, driving: torch.Tensor) -> dict:
    """Self-reconstruction of `driving` (B, 3, H, W) from `source` (B, 3, H, W):
    -> dict(recon (B, 3, H, W), driving_regions, source_regions)."""
    src = model.region_predictor(source)
    drv = model.region_predictor(driving)
    out = model.flow(source, {"mu": drv["mu"], "cov": drv["cov"]}, src)
    recon = model.generator.decode(model.generator.encode(source), out["flow"], out["occlusion"])
    return {"recon": recon, "driving_regions": drv, "source_regions": src}


@torch.no_grad()
def stage1_metrics(model, pairs: Iterable[tuple]) -> dict:
    """Over batches of (source, driving) frames: "L1" = mean |recon - driving| (images in
    [0, 1]); "region_distance" = mean over frames and regions of |mu(driving) -
    mu(recon)| (grid units, the region predictor run on both); "region_distance_px" the
    same in pixels of the model resolution; "frames" = how many driving frames.  Batches
    of (source, driving, source hands, driving hands), the hands' bones (B, H, 2, 2) of
    training.parts.hand_bones, add the error where the hands are drawn and where they
    leave a ghost: "hand_l1" = mean |recon - driving| near a hand of either frame (the
    hand term's measure), "vacated_l1" = near a source hand and not a driving one (where
    a hand left), "vacated_l1_still" = the same pixels of the source shown unchanged (what
    a warp that keeps the hand there scores)."""
    from ..training.parts import near_bones
    l1_sum, d_sum, n_px, n_reg, n_frames = 0.0, 0.0, 0, 0, 0
    hand = {"hand_l1": [0.0, 0.0], "vacated_l1": [0.0, 0.0], "vacated_l1_still": [0.0, 0.0]}
    with_hands = True                       # every batch brought the hands' bones
    size = None
    for batch in pairs:
        source, driving = batch[0], batch[1]
        r = reconstruct(model, source, driving)
        recon = r["recon"]
        size = driving.shape[-1]
        l1_sum += float((recon - driving).abs().sum())
        n_px += driving.numel()
        mu_rec = model.region_predictor(recon)["mu"]
        d = (mu_rec - r["driving_regions"]["mu"]).norm(dim=-1)
        d_sum += float(d.sum())
        n_reg += d.numel()
        n_frames += driving.shape[0]
        with_hands = with_hands and len(batch) == 4
        if len(batch) == 4:
            h, w = driving.shape[2:]
            ns, nd = near_bones(batch[2], h, w), near_bones(batch[3], h, w)
            err = (recon.float() - driving.float()).abs().mean(1, keepdim=True)
            still = (source.float() - driving.float()).abs().mean(1, keepdim=True)
            vac = ns * (1.0 - nd)
            for key, e, m in (("hand_l1", err, torch.maximum(ns, nd)), ("vacated_l1", err, vac),
                              ("vacated_l1_still", still, vac)):
                hand[key][0] += float((e * m).sum())
                hand[key][1] += float(m.sum())
    if n_frames == 0:
        raise ValueError("stage1_metrics got no frames")
    dist = d_sum / n_reg
    out = {"L1": l1_sum / n_px, "region_distance": dist,
           "region_distance_px": dist * size / 2.0, "frames": n_frames}
    if with_hands:
        out.update({k: (s / n if n > 0 else None) for k, (s, n) in hand.items()})
    return out


def reconstruction_l1(model, pairs) -> float:
    """Mean absolute reconstruction error (see `stage1_metrics`)."""
    return stage1_metrics(model, pairs)["L1"]


def region_distance(model, pairs) -> float:
    """Mean distance between region means of driving and reconstructed frames (grid units)."""
    return stage1_metrics(model, pairs)["region_distance"]


# ------------------------------------------------------------- frame space (2D joints)
#: frames per window of the pose features (1.28 s at 25 fps) and the step between windows
POSE_WINDOW = 32
POSE_STRIDE = 16
#: floor of a pose feature's standard deviation (features are in fractions of the side)
POSE_SCALE_FLOOR = 1e-4


def _joint_clips(clips) -> np.ndarray:
    x = np.asarray(clips, np.float64)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 2:
        raise ValueError(f"joint clips must be (N, T, J, 2); got {x.shape}")
    return x


def pose_features(clips, names, window: int = POSE_WINDOW, stride: int = POSE_STRIDE) -> np.ndarray:
    """Fixed kinematic and geometric features of 2D joint clips (N, T, J, 2) (fractions of
    the side), one row per window of `window` frames every `stride` (one window over the
    whole clip when it is shorter): per joint its mean position relative to the neck
    (where the arms are held, 2J), its mean speed and its mean acceleration magnitude
    (per frame, 2 x J): (N * windows, 4J), clips window-major within each clip."""
    x = _joint_clips(clips)
    N, T, J, _ = x.shape
    names = list(names)
    window = min(window, T)
    starts = list(range(0, T - window + 1, max(1, stride)))
    feats = []
    for s in starts:
        w = x[:, s:s + window]
        ref = w[:, :, names.index("neck")][:, :, None] if "neck" in names else w.mean(2, keepdims=True)
        pos = (w - ref).mean(1).reshape(N, -1)
        v = np.diff(w, axis=1)
        speed = np.linalg.norm(v, axis=-1).mean(1) if window > 1 else np.zeros((N, J))
        acc = (np.linalg.norm(np.diff(v, axis=1), axis=-1).mean(1) if window > 2
               else np.zeros((N, J)))
        feats.append(np.concatenate([pos, speed, acc], 1))
    return np.stack(feats, 1).reshape(N * len(starts), -1)


def pose_feature_scale(reference: np.ndarray) -> np.ndarray:
    """Per-feature standard deviation of the reference (real) features, floored: the unit
    each feature is measured in for FGD_pose and Diversity_pose."""
    return np.maximum(np.asarray(reference, np.float64).std(axis=0), POSE_SCALE_FLOOR)


#: the joints whose speed is the gesture amplitude
WRISTS = ("r_wrist", "l_wrist")


def wrist_speed(clips, names, wrists=WRISTS) -> float:
    """Mean speed of the wrists (both by default; fraction of the side per frame) over
    frames and clips of joint clips (N, T, J, 2)."""
    x = _joint_clips(clips)
    names = list(names)
    idx = [names.index(n) for n in wrists if n in names]
    if not idx:
        raise ValueError(f"wrist_speed needs joints named {' / '.join(wrists)}")
    if x.shape[1] < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(x[:, :, idx], axis=1), axis=-1).mean())


def amplitude_ratio(generated, real, names, wrists=WRISTS) -> float:
    """Gesture amplitude: mean wrist speed of the generated joint clips over that of the
    real ones (1: as lively; 0: still); NaN when the real wrists never move.  One wrist
    (wrists=("l_wrist",)) tells an arm that moves too little from the other moving too
    much, which the mean over both hides."""
    r = wrist_speed(real, names, wrists)
    return wrist_speed(generated, names, wrists) / r if r > 0 else float("nan")


class KeypointRegression:
    """MRAA's measure of how well regions capture parts: a linear map (least squares with
    a small ridge on standardised inputs) from a frame's region means and L factors
    (K x 5 numbers) to its 2D joints (J x 2)."""

    def __init__(self, ridge: float = 1e-3):
        self.ridge = float(ridge)

    @staticmethod
    def _x(regions) -> np.ndarray:
        r = np.asarray(regions, np.float64)
        return r.reshape(r.shape[0], -1)

    def fit(self, regions, joints) -> "KeypointRegression":
        """regions (N, K, 5), joints (N, J, 2)."""
        X, Y = self._x(regions), np.asarray(joints, np.float64)
        if X.shape[0] != Y.shape[0] or X.shape[0] < 2:
            raise ValueError(f"keypoint regression needs matching frames; got {X.shape[0]} "
                             f"regions and {Y.shape[0]} joints")
        self.shape = Y.shape[1:]
        Y = Y.reshape(len(Y), -1)
        self.mean, self.std = X.mean(0), np.maximum(X.std(0), 1e-8)
        Z = np.concatenate([(X - self.mean) / self.std, np.ones((len(X), 1))], 1)
        reg = self.ridge * len(X) * np.eye(Z.shape[1])
        reg[-1, -1] = 0.0                                   # the bias is not shrunk
        self.W = np.linalg.solve(Z.T @ Z + reg, Z.T @ Y)
        return self

    def predict(self, regions) -> np.ndarray:
        X = self._x(regions)
        Z = np.concatenate([(X - self.mean) / self.std, np.ones((len(X), 1))], 1)
        return (Z @ self.W).reshape(len(X), *self.shape)

    def error(self, regions, joints) -> float:
        """Mean Euclidean joint error, in the joints' units (fractions of the side)."""
        d = np.linalg.norm(self.predict(regions) - np.asarray(joints, np.float64), axis=-1)
        return float(d.mean())
