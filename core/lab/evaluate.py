"""`python -m core eval`: FGD, BC and Diversity of a model on a prepared dataset.

    python -m core eval --model M --data DATA [--split test|all] [--json OUT.json]
                        [--seed S] [--train-fgd-ae] [--fgd-ae FILE] [--fgd-steps N]
                        [--noquant-steps N] [--pairs N] [--device auto|cpu|cuda]
                        [--threads N]

What is measured (core/lab/metrics.py has the formulas)
---------------------------------------------------
The clips of the split (default `test`, the held-out videos; `all` for a dataset the
model never saw): every clip of cfg.clip_frames frames at the dataset's stride
(cfg.clip_stride) of every video of the split.  The ground-truth motion (mu, Lp of
every frame) is the model's own stage-1 region predictor run on the real frames; the
reference of a clip is its first frame (its GT regions), the audio features are the
dataset's cached MFCC windows and onset features of the clip's frames, pooled to the
code rate as at inference.  Rows:

GT                      the real motion.  FGD is 0 by definition (the paper's 0.00);
                        the FGD between two halves of the real clips (alternate clips
                        of the sorted list) is reported beside it as
                        "gt_fgd_halves" for scale.
ANGIE                   `motion.predict_motion`: GPT top-1 codes (conditioned on the
                        audio and the reference's regions), VQ decoder, cumulative sum
                        from the reference with the drift anchor
                        (GenerateOptions.anchor_s, regions.ANCHOR_S), + refinement.
ANGIE w/o refinement    the same codes, refinement off (GenerateOptions.refine=False).
ANGIE w/o drift anchor  the same codes, the paper's plain cumulative sum (anchor_s=0).
ANGIE w/o reference condition
                        the GPT given the mean reference instead of the clip's first
                        frame (`predict_motion(..., ref_condition=False)`), otherwise as
                        ANGIE: what the reference condition adds.
ANGIE w/o quantization  a continuous regression of the same motion (the paper's
                        ablation): `ContinuousRegressor`, per frame onset features and
                        the mean and standard deviation over the MFCC window ->
                        Linear -> Conv1d k5 -> BiLSTM -> Linear to d_mu, d_L of every
                        region; L1 on the per-channel-normalised GT deltas.  Trained
                        here (Adam 1e-3, --noquant-steps steps, default 600, batches
                        of 16 clips at random offsets) on the GT motion of DATA's train
                        split (of all of DATA when the train split is empty), seeded.
                        Its deltas are integrated from the reference; no refinement.
random codes            every code drawn uniformly from the M entries of each codebook
                        (seeded), decoded by the VQ, + refinement: the GPT's choice
                        replaced by chance.
mismatched audio        predict_motion (as ANGIE) from the audio features of another
                        clip of the split whose frames do not overlap this clip (another
                        video, or at least T frames away in the same one), assigned as a
                        seeded derangement; BC is measured against the clip's own audio.

FGD against the GT clips of the split; BC per clip against librosa onsets of the
clip's audio (`audio.onset_times` of the whole video's cached 16 kHz audio, then the
onsets inside the clip), mean over clips; Diversity over the row's clips (400 pairs, 5 seeds).

The motion autoencoder: the model file's `fgd` stage when it has one; `--fgd-ae FILE`
takes it from another file (e.g. RUN/fgd.safetensors); otherwise (or always with
--train-fgd-ae) one is trained here with `metrics.train_motion_ae` (--fgd-steps,
default 1500): on the train split's GT motion, or on all of DATA with --train-fgd-ae
(for a dataset the model never saw).  The JSON says which ("fgd_ae").

Stage 1: `metrics.stage1_metrics` on --pairs (default 64) (source, driving) frame pairs
of the split's clips (`ClipDataset.frame_pairs`, seeded): reconstruction L1 and the
region-mean distance, under "motion" in the JSON.

BC per motion beat (`metrics.beat_precision`, not in the paper) is reported beside:
the paper's BC averages over audio onsets and so rewards any motion with many speed
minima, this one averages over motion beats and counts the ones away from onsets.

Output: a markdown table on stdout (method | FGD | BC | Diversity | BC per motion
beat), the stage-1 table, and with --json: {"rows": {method: {"FGD", "BC",
"Diversity", "Diversity_std", "BC_motion"}},
"motion": {...}, "split", "clips", "fgd_ae", ...}.  Non-finite numbers are written as
null.  Progress goes to stderr.  Everything is seeded: the same options give the same
numbers on the same machine.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import metrics as Mx
from ..errors import AngieInputError
from ..framerate import NATIVE_FPS

ROWS = ("GT", "ANGIE", "ANGIE w/o refinement", "ANGIE w/o quantization", "random codes",
        "mismatched audio", "ANGIE w/o drift anchor", "ANGIE w/o reference condition")
NOQUANT_STEPS = 600
NOQUANT_BATCH = 16
NOQUANT_LR = 1e-3
NOQUANT_HIDDEN = 128
FGD_STEPS = 1500
STAGE1_PAIRS = 64


def _log(msg: str) -> None:
    print(f"eval: {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------ w/o quantization

def regressor_inputs(mfcc: np.ndarray, onset: np.ndarray) -> np.ndarray:
    """Per frame: onset features (D) + mean and std of the MFCC window (2 x 12)."""
    m = np.asarray(mfcc, np.float32)
    return np.concatenate([np.asarray(onset, np.float32), m.mean(axis=1), m.std(axis=1)], axis=1)


class ContinuousRegressor(nn.Module):
    """Audio features (B, T, F) -> normalised d_mu, d_L (B, T, K, 5) (the ablation
    without quantization).  Input and target normalisation are buffers."""

    def __init__(self, n_in: int, K: int, hidden: int = NOQUANT_HIDDEN):
        super().__init__()
        self.K = K
        self.register_buffer("in_mean", torch.zeros(n_in))
        self.register_buffer("in_std", torch.ones(n_in))
        self.register_buffer("out_std", torch.ones(5 * K))
        self.inp = nn.Linear(n_in, hidden)
        self.conv = nn.Conv1d(hidden, hidden, 5, 1, 2)
        self.lstm = nn.LSTM(hidden, hidden // 2, batch_first=True, bidirectional=True)
        self.out = nn.Linear(hidden, 5 * K)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """-> normalised deltas (B, T, K, 5)."""
        h = F.relu(self.inp((x - self.in_mean) / self.in_std))
        h = F.relu(self.conv(h.transpose(1, 2))).transpose(1, 2)
        h, _ = self.lstm(h)
        B, T = x.shape[:2]
        return self.out(h).view(B, T, self.K, 5)

    @torch.no_grad()
    def predict(self, feats: np.ndarray, mu0: torch.Tensor, Lp0: torch.Tensor) -> np.ndarray:
        """Features (T, F), reference (K, 2), (K, 3) -> motion (T, K, 5)."""
        from ..regions import from_deltas, positive_L
        x = torch.from_numpy(np.ascontiguousarray(feats, np.float32))[None]
        d = self(x) * self.out_std.view(1, 1, self.K, 5)
        mu, Lp = from_deltas(d[..., :2], d[..., 2:], mu0[None].float(), Lp0[None].float())
        return torch.cat([mu[0], positive_L(Lp[0])], -1).numpy()


def train_regressor(feats: list, motions: list, T: int, K: int, steps: int, seed: int,
                    progress=None) -> ContinuousRegressor:
    """feats[i] (n_i, F), motions[i] (n_i, K, 5) of the training videos."""
    keep = [i for i, m in enumerate(motions) if m.shape[0] >= T]
    if not keep:
        raise AngieInputError(f"no training video is {T} frames long; cannot train the "
                              "w/o-quantization regressor")
    feats = [np.asarray(feats[i], np.float32) for i in keep]
    motions = [np.asarray(motions[i], np.float32) for i in keep]
    allf = np.concatenate(feats)
    deltas = [np.concatenate([np.zeros_like(m[:1]), m[1:] - m[:-1]]) for m in motions]
    alld = np.concatenate([d[1:] for d in deltas]).reshape(-1, 5 * K)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = ContinuousRegressor(allf.shape[1], K)
    net.in_mean.copy_(torch.from_numpy(allf.mean(0)))
    net.in_std.copy_(torch.from_numpy(np.maximum(allf.std(0), 1e-4)))
    net.out_std.copy_(torch.from_numpy(np.maximum(np.abs(alld).std(0), 1e-6).astype(np.float32)))
    out_std = net.out_std.view(1, 1, K, 5)
    lengths = np.array([m.shape[0] - T + 1 for m in motions])
    p = lengths / lengths.sum()
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(net.parameters(), lr=NOQUANT_LR)
    net.train()
    for step in range(1, steps + 1):
        vids = rng.choice(len(motions), size=NOQUANT_BATCH, p=p)
        starts = [int(rng.integers(0, lengths[v])) for v in vids]
        x = torch.from_numpy(np.stack([feats[v][s:s + T] for v, s in zip(vids, starts)]))
        d = np.stack([deltas[v][s:s + T] for v, s in zip(vids, starts)])
        d[:, 0] = 0.0                                   # a clip starts from its first frame
        y = torch.from_numpy(d) / out_std
        loss = F.l1_loss(net(x)[:, 1:], y[:, 1:])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if progress is not None:
            progress(step, steps, float(loss.detach()))
    return net.eval()


# ------------------------------------------------------------------ helpers

def derangement(clips: list[tuple[int, int]], T: int, rng: np.random.Generator) -> list[int]:
    """For clips [(video, start)], a permutation p with p[i] != i whose clip p[i] does not
    overlap clip i (another video, or |start difference| >= T).  A random permutation
    repaired by swaps; where no permutation is found, each clip independently takes a
    random non-overlapping clip (or, failing that, any other clip)."""
    n = len(clips)
    if n < 2:
        raise AngieInputError("mismatched audio needs at least two clips")

    def ok(i, j):
        return i != j and (clips[i][0] != clips[j][0] or abs(clips[i][1] - clips[j][1]) >= T)

    perm = list(rng.permutation(n))
    for _ in range(50 * n):
        bad = [i for i in range(n) if not ok(i, perm[i])]
        if not bad:
            return [int(j) for j in perm]
        i = bad[int(rng.integers(len(bad)))]
        k = int(rng.integers(n))
        if ok(i, perm[k]) and ok(k, perm[i]):
            perm[i], perm[k] = perm[k], perm[i]
    out = []
    for i in range(n):
        cand = [j for j in range(n) if ok(i, j)] or [j for j in range(n) if j != i]
        out.append(int(cand[int(rng.integers(len(cand)))]))
    return out


def _finite(x):
    return float(x) if x is not None and math.isfinite(float(x)) else None


def _fmt(x, nd=3):
    return "n/a" if x is None or not math.isfinite(float(x)) else f"{float(x):.{nd}f}"


def markdown_table(rows: dict) -> str:
    lines = ["| method | FGD | BC | Diversity | BC per motion beat |", "|---|---|---|---|---|"]
    for name, r in rows.items():
        div = _fmt(r["Diversity"], 3)
        if r.get("Diversity_std") is not None and math.isfinite(r["Diversity_std"]):
            div += f" ± {r['Diversity_std']:.3f}"
        lines.append(f"| {name} | {_fmt(r['FGD'])} | {_fmt(r['BC'])} | {div} | "
                     f"{_fmt(r.get('BC_motion'))} |")
    return "\n".join(lines)


def stage1_table(m: dict) -> str:
    return "\n".join([
        "| stage 1 (self-reconstruction) | value |", "|---|---|",
        f"| reconstruction L1 (images in [0, 1]) | {_fmt(m['L1'], 4)} |",
        f"| region-mean distance, driving vs reconstructed (grid units) | "
        f"{_fmt(m['region_distance'], 4)} |",
        f"| region-mean distance (pixels at {m['image_size']} px) | "
        f"{_fmt(m['region_distance_px'], 3)} |",
        f"| frame pairs | {m['frames']} |"])


def _video_audio_onsets(ds, vi: int, cfg) -> np.ndarray:
    import soundfile as sf

    from ..audio import onset_times
    path = os.path.join(ds.video_dir(vi), "audio.wav")
    try:
        wave, sr = sf.read(path, dtype="float32", always_2d=False)
    except Exception as e:  # noqa: BLE001
        raise AngieInputError(f"dataset audio '{path}' is unreadable ({e}); prepare the data again") from None
    if wave.ndim > 1:
        wave = wave.mean(axis=1)
    if sr != cfg.audio.sample_rate:
        raise AngieInputError(f"dataset audio '{path}' is {sr} Hz, the model needs "
                              f"{cfg.audio.sample_rate}; prepare the data again")
    return onset_times(wave, cfg.audio)


def _motion_of(ds, model, device, what: str) -> dict:
    from .train import extract_motion
    t0 = time.monotonic()

    def prog(done, total, el):
        _log(f"{what}: GT motion {done}/{total} frames ({done / max(el, 1e-9):.0f} fps)")
    m = extract_motion(model, ds, device, progress=prog)
    _log(f"{what}: GT motion of {len(ds.videos)} videos in {time.monotonic() - t0:.1f} s")
    return {vid: np.concatenate([mu, Lp], axis=-1).astype(np.float32) for vid, (mu, Lp) in m.items()}


# ------------------------------------------------------------------ main evaluation

def evaluate(model_path: str, data: str, split: str = "test", seed: int = 0,
             train_fgd_ae: bool = False, fgd_ae_path: str | None = None,
             fgd_steps: int = FGD_STEPS, noquant_steps: int = NOQUANT_STEPS,
             pairs: int = STAGE1_PAIRS, device: str = "auto") -> dict:
    from ..audio import pool_to_codes
    from .data import ClipDataset, frames_to_tensor
    from ..models.angie import load_model
    from ..models.motion_ae import load_from_file
    from ..motion import predict_motion
    from ..options import GenerateOptions
    from ..runtime import resolve_device

    if split not in ("test", "all"):
        raise AngieInputError(f"--split '{split}' is not test or all")
    dev = resolve_device(device)
    torch.manual_seed(seed)
    t_start = time.monotonic()
    _log(f"loading {model_path}")
    model = load_model(model_path, stages_required=("motion", "vq", "gpt"), device=dev)
    cfg = model.cfg
    T, K = cfg.clip_frames, cfg.num_regions
    ds = ClipDataset(data, split, cfg)
    if len(ds) < 2:
        hint = " (use --split all for a dataset the model never saw)" if split == "test" else ""
        raise AngieInputError(f"dataset '{data}' has {len(ds)} {split} clips of {T} frames; the "
                              f"metrics need at least 2{hint}")
    train_ds = ClipDataset(data, "train", cfg)
    if len(train_ds) == 0:
        train_ds = ClipDataset(data, "all", cfg)
    all_ds = ClipDataset(data, "all", cfg)
    _log(f"{len(ds)} {split} clips of {T} frames from {len(ds.videos)} videos; "
         f"{len(train_ds)} {train_ds.split} clips for what is trained here")

    # --- GT motion ------------------------------------------------------------------
    if train_fgd_ae or split == "all" or train_ds.split == "all":
        motion = _motion_of(all_ds, model, dev, "all")
    else:
        motion = _motion_of(ds, model, dev, split)
        motion.update(_motion_of(train_ds, model, dev, train_ds.split))
    gt = np.stack([motion[ds.videos[vi]["id"]][s:s + T] for vi, s in ds.clips])

    # --- the motion autoencoder -----------------------------------------------------
    ae, ae_src = None, None
    if not train_fgd_ae:
        if fgd_ae_path:
            ae = load_from_file(fgd_ae_path, cfg)
            if ae is None:
                raise AngieInputError(f"'{fgd_ae_path}' holds no motion autoencoder for config "
                                      f"'{cfg.name}'; train one (python -m core train --stage fgd)")
            ae_src = f"file {fgd_ae_path}"
        elif "fgd" in getattr(model, "loaded_stages", ()):
            ae = getattr(model, "fgd_ae", None)
            ae = ae if ae is not None else load_from_file(model_path, cfg)
            ae_src = "model file" if ae is not None else None
    if ae is None:
        src_ds = all_ds if train_fgd_ae else train_ds
        motions = [motion[v["id"]] for v in src_ds.videos]
        what = "all of DATA" if src_ds.split == "all" else "DATA's train split"
        _log(f"training the FGD motion autoencoder on {what} ({len(src_ds.videos)} videos), "
             f"{fgd_steps} steps")
        t0 = time.monotonic()
        last = [t0]

        def ae_prog(step, steps, loss):
            now = time.monotonic()
            if now - last[0] > 10 or step == steps:
                last[0] = now
                _log(f"fgd ae: step {step}/{steps} loss {loss:.4g}")
        ae = Mx.train_motion_ae(motions, cfg, steps=fgd_steps, seed=seed, progress=ae_prog,
                                device=dev)
        ae_src = (f"trained on {what} ({len(src_ds.videos)} videos, {fgd_steps} steps, "
                  f"seed {seed})")
    ae = ae.cpu().eval()
    _log(f"FGD autoencoder: {ae_src}")

    # --- audio of the clips -----------------------------------------------------------
    onsets = {vi: _video_audio_onsets(ds, vi, cfg) for vi in range(len(ds.videos))}
    beats = [onsets[vi] - s / NATIVE_FPS for vi, s in ds.clips]
    clips = [ds[i] for i in range(len(ds))]
    mfcc = [np.ascontiguousarray(c.mfcc, np.float32) for c in clips]
    onset = [np.ascontiguousarray(c.onset, np.float32) for c in clips]
    onset_codes = [pool_to_codes(o, cfg.vq.downsample) for o in onset]

    # --- generated motion -------------------------------------------------------------
    opts = GenerateOptions(seed=seed, refine=True, device=str(dev))
    opts_noref = GenerateOptions(seed=seed, refine=False, device=str(dev))
    opts_noanchor = GenerateOptions(seed=seed, refine=True, anchor_s=0.0, device=str(dev))
    rows_motion: dict[str, list] = {r: [] for r in ROWS if r != "GT"}
    perm = derangement(ds.clips, T, np.random.default_rng(seed + 7))
    M_mu, M_L = model.vq.quant_mu.M, model.vq.quant_L.M
    gen = torch.Generator().manual_seed(seed + 11)

    def as_np(m):
        return torch.cat([m.mu, m.Lp], -1).float().cpu().numpy()

    t0 = time.monotonic()
    for i in range(len(clips)):
        g = torch.from_numpy(gt[i, 0]).to(dev)
        mu0, Lp0 = g[:, :2], g[:, 2:]
        m = predict_motion(model, mfcc[i], onset_codes[i], mu0, Lp0, opts)
        rows_motion["ANGIE"].append(as_np(m))
        codes = (m.codes_mu[None], m.codes_L[None])
        rows_motion["ANGIE w/o refinement"].append(
            as_np(predict_motion(model, mfcc[i], onset_codes[i], mu0, Lp0, opts_noref, codes=codes)))
        rows_motion["ANGIE w/o drift anchor"].append(   # the paper's plain cumulative sum
            as_np(predict_motion(model, mfcc[i], onset_codes[i], mu0, Lp0, opts_noanchor, codes=codes)))
        rows_motion["ANGIE w/o reference condition"].append(
            as_np(predict_motion(model, mfcc[i], onset_codes[i], mu0, Lp0, opts, ref_condition=False)))
        n_codes = m.codes_mu.shape[0]
        rc_mu = torch.randint(0, M_mu, (1, n_codes), generator=gen)
        rc_L = torch.randint(0, M_L, (1, n_codes), generator=gen)
        rows_motion["random codes"].append(
            as_np(predict_motion(model, mfcc[i], onset_codes[i], mu0, Lp0, opts, codes=(rc_mu, rc_L))))
        j = perm[i]
        rows_motion["mismatched audio"].append(
            as_np(predict_motion(model, mfcc[j], onset_codes[j], mu0, Lp0, opts)))
        if (i + 1) % 20 == 0 or i + 1 == len(clips):
            _log(f"generated {i + 1}/{len(clips)} clips ({time.monotonic() - t0:.1f} s)")

    # --- w/o quantization -------------------------------------------------------------
    tr_feats, tr_mot = [], []
    for vi, v in enumerate(train_ds.videos):
        _, mf, on = train_ds.arrays(vi)
        tr_feats.append(regressor_inputs(np.asarray(mf), np.asarray(on)))
        tr_mot.append(motion[v["id"]])
    _log(f"training the w/o-quantization regressor on {len(train_ds.videos)} {train_ds.split} "
         f"videos, {noquant_steps} steps")
    last = [time.monotonic()]

    def rq_prog(step, steps, loss):
        now = time.monotonic()
        if now - last[0] > 10 or step == steps:
            last[0] = now
            _log(f"w/o quantization: step {step}/{steps} loss {loss:.4g}")
    reg = train_regressor(tr_feats, tr_mot, T, K, noquant_steps, seed, rq_prog)
    for i in range(len(clips)):
        g = torch.from_numpy(gt[i, 0])
        rows_motion["ANGIE w/o quantization"].append(
            reg.predict(regressor_inputs(mfcc[i], onset[i]), g[:, :2], g[:, 2:]))

    # --- metrics ------------------------------------------------------------------------
    _log("computing FGD, BC, Diversity")
    real_f = Mx.ae_features(ae, gt)
    results = {}
    all_rows = {"GT": gt, **{k: np.stack(v) for k, v in rows_motion.items()}}
    for name in ROWS:
        x = all_rows[name]
        if not np.isfinite(x).all():
            _log(f"warning: row '{name}' has non-finite motion; its metrics are n/a")
            results[name] = {"FGD": float("nan"), "BC": float("nan"),
                             "Diversity": float("nan"), "Diversity_std": float("nan"),
                             "BC_motion": float("nan")}
            continue
        f = Mx.ae_features(ae, x)
        fg = 0.0 if name == "GT" else Mx.frechet_distance(real_f, f)
        bc = Mx.mean_bc(beats, list(x), NATIVE_FPS)
        dm, dsd = Mx.diversity_of_features(f, 400, 5, seed)
        bcm = Mx.mean_beat_precision(beats, list(x), NATIVE_FPS)
        results[name] = {"FGD": fg, "BC": bc, "Diversity": dm, "Diversity_std": dsd,
                         "BC_motion": bcm}
    halves = None
    if len(gt) >= 4:
        halves = Mx.frechet_distance(real_f[0::2], real_f[1::2])

    # --- stage 1 ------------------------------------------------------------------------
    _log(f"stage-1 metrics on {pairs} frame pairs")
    rng = np.random.default_rng(seed + 3)
    src, drv = ds.frame_pairs(rng, pairs)

    def batches():
        for a in range(0, pairs, 16):
            yield (frames_to_tensor(src[a:a + 16], dev), frames_to_tensor(drv[a:a + 16], dev))
    stage1 = Mx.stage1_metrics(model, batches())
    stage1["image_size"] = cfg.image_size

    n_beats = sum(int(((b >= 0) & (b < T / NATIVE_FPS)).sum()) for b in beats)
    out = {
        "rows": {k: {kk: _finite(vv) for kk, vv in r.items()} for k, r in results.items()},
        "motion": {k: (_finite(v) if isinstance(v, float) else v) for k, v in stage1.items()},
        "split": split, "clips": len(ds), "videos": len(ds.videos), "clip_frames": T,
        "fgd_ae": ae_src, "gt_fgd_halves": _finite(halves) if halves is not None else None,
        "noquant": f"ContinuousRegressor trained here on {len(train_ds.videos)} "
                   f"{train_ds.split} videos of DATA, {noquant_steps} steps, seed {seed}",
        "audio_onsets": n_beats, "model": os.path.abspath(model_path),
        "data": os.path.abspath(data), "seed": seed, "config": cfg.name,
        "bc": {"sigma_s": Mx.BC_SIGMA, "drop": Mx.BEAT_DROP, "smooth_frames": Mx.SPEED_SMOOTH_FRAMES},
        "diversity": {"pairs": 400, "seeds": 5},
        "seconds": round(time.monotonic() - t_start, 1),
    }
    return out


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core eval",
                                description="FGD, BC and Diversity of a model on a prepared dataset "
                                            "(see core/lab/evaluate.py for the rows).")
    p.add_argument("--model", required=True, help="model file (.safetensors, all stages)")
    p.add_argument("--data", required=True, help="dataset folder from `python -m core prepare`")
    p.add_argument("--split", choices=("test", "all"), default="test",
                   help="test: the held-out videos (default); all: every video (unseen data)")
    p.add_argument("--json", default=None, help="write the results to this JSON file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--train-fgd-ae", action="store_true",
                   help="train a new FGD autoencoder on all of DATA (for a dataset the model never saw)")
    p.add_argument("--fgd-ae", default=None, help="take the FGD autoencoder from this file "
                   "(e.g. RUN/fgd.safetensors) instead of the model file")
    p.add_argument("--fgd-steps", type=int, default=FGD_STEPS,
                   help=f"steps of an autoencoder trained here (default {FGD_STEPS})")
    p.add_argument("--noquant-steps", type=int, default=NOQUANT_STEPS,
                   help=f"steps of the w/o-quantization regressor (default {NOQUANT_STEPS})")
    p.add_argument("--pairs", type=int, default=STAGE1_PAIRS,
                   help=f"frame pairs of the stage-1 metrics (default {STAGE1_PAIRS})")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads of torch (default: torch's choice; 1 is often fastest "
                        "on a busy machine, the networks are small)")
    a = p.parse_args(argv)
    if a.threads is not None:
        if a.threads < 1:
            raise AngieInputError("--threads must be at least 1")
        torch.set_num_threads(a.threads)
    for name in ("fgd_steps", "noquant_steps", "pairs"):
        if getattr(a, name) < 1:
            raise AngieInputError(f"--{name.replace('_', '-')} must be at least 1")
    res = evaluate(a.model, a.data, a.split, a.seed, a.train_fgd_ae, a.fgd_ae, a.fgd_steps,
                   a.noquant_steps, a.pairs, a.device)
    print(f"{res['clips']} {res['split']} clips ({res['videos']} videos) of {res['clip_frames']} "
          f"frames; FGD autoencoder: {res['fgd_ae']}\n")
    print(markdown_table(res["rows"]))
    print()
    print(stage1_table(res["motion"]))
    if a.json:
        tmp = f"{a.json}.tmp-{os.getpid()}"
        folder = os.path.dirname(os.path.abspath(a.json))
        os.makedirs(folder, exist_ok=True)
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(res, f, indent=1, allow_nan=False)
        os.replace(tmp, a.json)
        _log(f"wrote {a.json}")
    _log(f"done in {res['seconds']:.1f} s")
    return 0
