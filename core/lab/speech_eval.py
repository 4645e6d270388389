"""`python -m core eval-speech`: does the model gesture to speech it never heard, and rest
in its pauses? (issue 14, section 2.)

Three groups of speech drive the model from one picture:
- `train voices`: held-out clips of the synthetic speakers it was trained on (--data);
- `unheard synthesizers`: sentences spoken by the voices of synth version 4's unheard
  pool (espeak-ng dialects, variants and languages and flite voices that no training
  footage uses; Debian packages espeak-ng and flite; made here, in --out);
- `human`: recorded human speech, the phrases of alsa-utils' speaker-test sounds
  (/usr/share/sounds/alsa, a person saying "front left" ...), joined with pauses.

Per group: the mean speed of the region means (% of the frame width per frame) in speech
and in pauses of at least 0.4 s (frames whose level is 30 dB below the clip's loud
frames), `speech_pause_ratio` = speech / pause and `unheard_speed_ratio` = speech speed
of a group / that of the train voices.  With --pose the same on the wrists the pose
extractor reads from the rendered frames.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

PAUSE_MIN_S = 0.4
SILENCE_DB = -30.0          # below the clip's 95th-percentile frame level
GAP_S = 0.8                 # silence between the sentences of a made clip
#: sentences per unheard clip, and the rate and pitch the voices speak at
SENTENCES_PER_CLIP = 4
WPM, PITCH = 160, 50
HUMAN_DIR = "/usr/share/sounds/alsa"
HUMAN_FILES = ("Front_Center.wav", "Front_Left.wav", "Front_Right.wav", "Rear_Center.wav",
               "Rear_Left.wav", "Rear_Right.wav", "Side_Left.wav", "Side_Right.wav")


def _log(msg: str) -> None:
    print(f"eval-speech: {msg}", file=sys.stderr, flush=True)


def _join(waves: list, sr: int) -> np.ndarray:
    gap = np.zeros(int(GAP_S * sr), np.float32)
    parts = [gap]
    for w in waves:
        parts += [w.astype(np.float32), gap]
    return np.concatenate(parts)


def _voice(name: str) -> dict:
    from .synth_speech import FLITE_F0, voice_language
    engine, v = name.split(":", 1)
    out = {"name": name, "engine": engine, "voice": v, "language": voice_language(name), "wpm": WPM}
    if engine == "espeak-ng":
        out["pitch"] = PITCH
    else:
        out["duration_stretch"], out["f0_mean"] = 1.0, FLITE_F0.get(v, 120.0)
    return out


def make_unheard(out: str, sr: int = 16000) -> dict:
    """A clip per voice of synth version 4's unheard pool (synth_speech.UNHEARD_VOICES:
    never heard by a model of version 2, 3 or 4 footage), SENTENCES_PER_CLIP sentences
    of its language joined with GAP_S of silence, and the human clip, in out/ ->
    {group: [wav paths]}."""
    import soundfile as sf

    from ..audio import load_audio
    from . import synth_speech as V
    tools = V.check_tools()
    os.makedirs(out, exist_ok=True)
    groups = {"unheard synthesizers": [], "human": []}
    tmp = os.path.join(out, "tmp.wav")
    for name in V.UNHEARD_VOICES:
        voice = _voice(name)
        waves = []
        for text in V.SENTENCES[voice["language"]][-SENTENCES_PER_CLIP:]:
            V._tts(voice, text, tmp, tools)
            waves.append(load_audio(tmp, sr))
        path = os.path.join(out, name.replace(":", "_").replace("+", "_") + ".wav")
        sf.write(path, _join(waves, sr), sr, subtype="PCM_16")
        groups["unheard synthesizers"].append(path)
    human = [os.path.join(HUMAN_DIR, f) for f in HUMAN_FILES if os.path.exists(os.path.join(HUMAN_DIR, f))]
    if human:
        path = os.path.join(out, "human_alsa.wav")
        sf.write(path, _join([load_audio(p, sr) for p in human], sr), sr, subtype="PCM_16")
        groups["human"].append(path)
    else:
        _log(f"no human speech in {HUMAN_DIR} (apt-get install alsa-utils); the human row is left out")
    if os.path.exists(tmp):
        os.remove(tmp)
    return groups


def pause_mask(wave: np.ndarray, sr: int, n: int, fps: float = 25.0) -> np.ndarray:
    """(n,) bool: frame t lies in a pause of at least PAUSE_MIN_S (its 1/fps window is
    SILENCE_DB below the clip's 95th-percentile frame level, as are its neighbours')."""
    hop = sr / fps
    level = np.full(n, -120.0)
    for t in range(n):
        a, b = int(t * hop), int((t + 1) * hop)
        seg = wave[a:b]
        if seg.size:
            level[t] = 10 * np.log10(float(np.mean(seg.astype(np.float64) ** 2)) + 1e-12)
    quiet = level < np.percentile(level, 95) + SILENCE_DB
    out = np.zeros(n, bool)
    need = int(round(PAUSE_MIN_S * fps))
    t = 0
    while t < n:
        if quiet[t]:
            u = t
            while u < n and quiet[u]:
                u += 1
            if u - t >= need:
                out[t:u] = True
            t = u
        else:
            t += 1
    return out


def speeds(track: np.ndarray, pauses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame speed of a track (n, P, 2) (fractions of the width), mean over its points,
    in % of the width per frame, split by pause_mask -> (speech speeds, pause speeds)."""
    v = np.linalg.norm(np.diff(track, axis=0), axis=-1).mean(-1) * 100.0
    p = pauses[1:len(v) + 1] & pauses[:len(v)]
    return v[~p], v[p]


def drive(model, source, wave_path: str, opts, dev, pose_net=None) -> dict:
    """Motion (and with a pose extractor the wrists of the rendered frames) of one audio."""
    import torch

    from ..audio import load_audio
    from ..infer import prepare_audio
    from ..motion import predict_motion, resample_motion
    from ..render import FrameRenderer
    cfg = model.cfg
    r = FrameRenderer(model, source, opts.precision)
    n_out, mfcc, onset_codes = prepare_audio(wave_path, cfg, opts)
    with torch.no_grad():
        motion = predict_motion(model, mfcc, onset_codes, r.mu0, r.Lp0, opts)
        mu, Lp = resample_motion(motion, n_out, opts.fps)
    wave = load_audio(wave_path, cfg.audio.sample_rate)
    pauses = pause_mask(wave, cfg.audio.sample_rate, n_out, opts.fps)
    regions = (mu.float().cpu().numpy() + 1.0) / 2.0          # grid units -> fraction of the side
    out = {"regions": speeds(regions, pauses), "pause_frames": int(pauses.sum()), "frames": n_out}
    if pose_net is not None:
        js = []
        with torch.no_grad():
            for a in range(0, n_out, 32):
                frames = r.render(mu[a:a + 32].to(dev), Lp[a:a + 32].to(dev))
                js.append(pose_net(frames.float()).cpu().numpy())
        j = np.concatenate(js)
        names = list(pose_net.names)
        wrists = j[:, [names.index("r_wrist"), names.index("l_wrist")]]
        out["wrists"] = speeds(wrists, pauses)
    return out


def summarise(results: dict) -> dict:
    """{group: {track: {speech, pause, speech_pause_ratio, unheard_speed_ratio}}}."""
    out = {}
    for group, clips in results.items():
        out[group] = {}
        for track in ("regions", "wrists"):
            if not clips or track not in clips[0]:
                continue
            sp = np.concatenate([c[track][0] for c in clips])
            pa = np.concatenate([c[track][1] for c in clips])
            s, p = float(sp.mean()), (float(pa.mean()) if pa.size else float("nan"))
            out[group][track] = {"speech": s, "pause": p, "speech_pause_ratio": s / p if pa.size else None,
                                 "speech_frames": int(sp.size), "pause_frames": int(pa.size)}
    base = out.get("train voices", {})
    for group in out:
        for track, r in out[group].items():
            b = base.get(track, {}).get("speech")
            r["unheard_speed_ratio"] = r["speech"] / b if b else None
    return out


def train_voice_clips(data: str, limit: int) -> list[str]:
    """audio.wav of up to `limit` test videos of a prepared dataset (spread over speakers;
    every video where it has no test split)."""
    from ..training.data import load_index
    videos = load_index(data)["videos"]
    videos = [v for v in videos if v.get("split") == "test"] or videos
    videos = videos[::max(1, len(videos) // max(limit, 1))][:limit]
    return [os.path.join(data, "videos", v["id"], "audio.wav") for v in videos]


def main(argv=None) -> int:
    from ..options import add_decoding_args
    from .evaluate import decoding_from_args
    p = argparse.ArgumentParser(prog="python -m core eval-speech", description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--image", required=True, help="the reference picture")
    p.add_argument("--data", required=True, help="prepared dataset of the training speakers "
                   "(its test clips' audio is the train-voices group)")
    p.add_argument("--train-clips", type=int, default=8)
    p.add_argument("--out", required=True, help="folder for the unheard speech it makes")
    p.add_argument("--pose", default=None, help="pose extractor: also the wrists of the rendered frames")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--json", default=None)
    add_decoding_args(p)
    a = p.parse_args(argv)
    decoding = decoding_from_args(a)
    import torch

    from ..images import load_reference
    from ..models.angie import load_model
    from ..options import GenerateOptions
    from ..runtime import resolve_device
    if a.threads:
        torch.set_num_threads(a.threads)
    dev = resolve_device(a.device)
    model = load_model(a.model, device=dev)
    source = load_reference(a.image, model.cfg.image_size)[0].to(dev)
    pose_net = None
    if a.pose:
        from .pose import load_pose
        pose_net = load_pose(a.pose, dev)
    groups = {"train voices": train_voice_clips(a.data, a.train_clips), **make_unheard(a.out)}
    opts = GenerateOptions(seed=a.seed, device=a.device, **decoding)
    results = {}
    for group, paths in groups.items():
        results[group] = []
        for path in paths:
            r = drive(model, source, path, opts, dev, pose_net)
            results[group].append(r)
            shown = os.path.basename(os.path.dirname(path) if path.endswith("audio.wav") else path)
            _log(f"{group}: {shown} {r['frames']} frames, {r['pause_frames']} in pauses")
    summary = summarise(results)
    print("| speech | track | speed in speech | speed in pauses | speech_pause_ratio | unheard_speed_ratio |")
    print("|---|---|---|---|---|---|")
    for group, tracks in summary.items():
        for track, r in tracks.items():
            ratio = "-" if r["speech_pause_ratio"] is None else f"{r['speech_pause_ratio']:.2f}"
            un = "-" if r["unheard_speed_ratio"] is None else f"{r['unheard_speed_ratio']:.2f}"
            print(f"| {group} ({len(groups[group])} clips) | {track} | {r['speech']:.3f} | {r['pause']:.3f} | "
                  f"{ratio} | {un} |")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump({"summary": summary, "clips": {g: [os.path.abspath(x) for x in v] for g, v in groups.items()},
                       "model": os.path.abspath(a.model), "image": os.path.abspath(a.image),
                       "decoding": decoding, "pause_min_s": PAUSE_MIN_S, "silence_db": SILENCE_DB}, f, indent=1)
    return 0
