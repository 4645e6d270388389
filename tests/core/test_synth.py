"""The synthetic speaker benchmark: deterministic, and its motion is caused by its audio."""
import json
import os

import numpy as np
import pytest

from core.lab import synth

FPS = 25
SIZE = 32
SECONDS = 20.0


@pytest.fixture(scope="module")
def clips():
    """Speakers 0 and 1, one 20 s clip each, at 32 x 32."""
    return {i: synth.render_clip(synth.SPEAKERS[i], 11 + i, SECONDS, FPS, SIZE) for i in (0, 1)}


def pixel_energy(frames):
    """E[k] = mean |frame k - frame k-1| (E[0] = 0)."""
    f = frames.astype(np.float32)
    e = np.zeros(len(f))
    e[1:] = np.abs(f[1:] - f[:-1]).mean(axis=(1, 2, 3))
    return e


def joint_speed(meta):
    """Angular speed of the arm joints per frame (rad / frame)."""
    J = np.asarray(meta["joints"])
    names = meta["joint_names"]
    arm = [names.index(n) for n in names if n[2:] in ("shoulder", "elbow", "wrist")]
    v = np.zeros(len(J))
    v[1:] = np.abs(np.diff(J[:, arm], axis=0)).sum(1)
    return v


def peak_ratio(signal, beats, n_random=400, seed=0):
    """Mean over beats of max(signal) within +/-1 frame of the beat frame, over the
    same at random frames."""
    def win(k):
        return signal[max(k - 1, 0):k + 2].max()
    bk = np.round(np.asarray(beats) * FPS).astype(int)
    rk = np.random.default_rng(seed).integers(0, len(signal), n_random)
    return np.mean([win(k) for k in bk]) / np.mean([win(k) for k in rk])


def masks(meta, n):
    t = np.arange(n) / FPS
    pause = np.zeros(n, bool)
    for a, b in meta["pauses"]:
        if b - a >= 0.5:      # pause interiors: after the release, before the next attack
            pause |= (t >= a + 0.35) & (t < b - 0.1)
    speech = np.zeros(n, bool)
    for a, b in meta["phrases"]:
        speech |= (t >= a) & (t < b)
    return pause, speech


def test_deterministic_for_a_seed():
    a1, f1, m1 = synth.render_clip(synth.SPEAKERS[0], 3, 3.0, FPS, SIZE)
    a2, f2, m2 = synth.render_clip(synth.SPEAKERS[0], 3, 3.0, FPS, SIZE)
    assert a1.tobytes() == a2.tobytes()
    assert f1.tobytes() == f2.tobytes()
    assert np.array_equal(m1["joints"], m2["joints"])
    assert m1["beats"] == m2["beats"]
    a3, f3, m3 = synth.render_clip(synth.SPEAKERS[0], 4, 3.0, FPS, SIZE)
    assert not np.array_equal(a1, a3)
    assert not np.array_equal(f1, f3)
    assert m1["beats"] != m3["beats"]


@pytest.mark.parametrize("seconds,fps", [(3.3, 25), (2.05, 24), (2.0, 25)])
def test_frame_count_and_audio_length(seconds, fps):
    audio, frames, meta = synth.render_clip(synth.SPEAKERS[1], 0, seconds, fps, SIZE)
    T = int(np.ceil(seconds * fps - 1e-9))
    assert frames.shape == (T, SIZE, SIZE, 3) and frames.dtype == np.uint8
    assert meta["n_frames"] == T and len(meta["joints"]) == T
    assert audio.dtype == np.float32 and audio.shape == (int(round(seconds * 16000)),)
    assert np.abs(audio).max() < 1.0 and np.isfinite(audio).all()


def test_motion_peaks_on_beats(clips):
    for i, (_audio, frames, meta) in clips.items():
        assert len(meta["beats"]) >= 10
        r_pix = peak_ratio(pixel_energy(frames), meta["beats"])
        r_gt = peak_ratio(joint_speed(meta), meta["beats"])
        assert r_pix > 2.0, (i, r_pix)
        assert r_gt > 2.0, (i, r_gt)


def test_still_in_pauses(clips):
    for i, (audio, frames, meta) in clips.items():
        e = pixel_energy(frames)
        pause, speech = masks(meta, len(frames))
        assert pause.sum() >= 10 and speech.sum() >= 100
        assert e[pause].mean() < 0.05 * e[speech].mean(), (i, e[pause].mean(), e[speech].mean())
        # the arms are at their rest pose in pause interiors
        J = np.asarray(meta["joints"])
        arm = [meta["joint_names"].index(n) for n in ("r_shoulder", "r_elbow", "l_shoulder",
                                                      "l_elbow")]
        rest = np.array([synth.REST["shoulder"], synth.REST["elbow"]] * 2)
        assert np.abs(J[pause][:, arm] - rest).max() < 0.02
        # and the audio is silent there
        n = len(audio)
        t = np.arange(n) / 16000
        amask = np.zeros(n, bool)
        for a, b in meta["pauses"]:
            if b - a >= 0.5:
                amask |= (t >= a + 0.1) & (t < b - 0.1)
        assert np.sqrt(np.mean(audio[amask] ** 2)) < 0.01 * np.sqrt(np.mean(audio ** 2))


def test_speakers_differ_in_appearance_and_style(clips):
    f0, f1 = clips[0][1], clips[1][1]
    mean0 = f0.reshape(-1, 3).mean(0)
    mean1 = f1.reshape(-1, 3).mean(0)
    assert np.abs(mean0 - mean1).sum() > 15.0

    def usage(meta):
        J = np.asarray(meta["joints"])
        n = meta["joint_names"]
        v = np.abs(np.diff(J, axis=0))
        right = v[:, [n.index(k) for k in ("r_shoulder", "r_elbow", "r_wrist")]].sum()
        left = v[:, [n.index(k) for k in ("l_shoulder", "l_elbow", "l_wrist")]].sum()
        return right / left
    assert usage(clips[0][2]) > 3.0          # speaker 0: mostly the right arm
    assert 0.5 < usage(clips[1][2]) < 2.0    # speaker 1: both arms
    assert clips[0][2]["style"]["gesture"]["strokes"] != clips[1][2]["style"]["gesture"]["strokes"]


def test_beats_are_audio_onsets(clips):
    import librosa
    for i, (audio, _frames, meta) in clips.items():
        onsets = librosa.onset.onset_detect(y=audio, sr=16000, units="time")
        beats = np.asarray(meta["beats"])
        dist = np.abs(beats[:, None] - onsets[None, :]).min(1)
        assert (dist <= 0.06).mean() > 0.7, (i, dist)


def test_batons_put_motion_beats_on_the_syllables():
    """Between strokes every unstressed syllable moves the arm (a baton), so the arms'
    speed minima meet most audio onsets, as a real speaker's do (the paper's GT BC is
    0.71-0.84); without batons (style baton 0) the same clip scores far lower."""
    import copy

    import librosa

    from core.lab import metrics
    for i in (0, 1):
        scores = {}
        for baton in (None, 0.0):
            style = copy.deepcopy(synth.SPEAKERS[i])
            if baton is not None:
                style["gesture"]["baton"] = baton
            audio, J, meta = synth._plan_clip(style, 11 + i, SECONDS, FPS)
            arm = [meta["joint_names"].index(n) for n in meta["joint_names"]
                   if n[2:] in ("shoulder", "elbow", "wrist")]
            motion = np.stack([J[:, arm], np.zeros((len(J), len(arm)))], -1)
            onsets = librosa.onset.onset_detect(y=audio, sr=16000, units="time")
            scores[baton] = metrics.beat_consistency(onsets, motion, FPS)
        assert scores[None] > 0.68, (i, scores)
        assert scores[None] > scores[0.0] + 0.15, (i, scores)


def test_styles_and_lengths():
    assert len(synth.SPEAKERS) >= 2
    s = synth.speaker_style(6)
    json.dumps(s)
    assert s["name"] != synth.speaker_style(2)["name"]
    assert synth.speaker_style(6) == s
    assert synth.clip_lengths(5, 20) == [20.0] * 15
    assert synth.clip_lengths(0.2, 20) == [12.0]
    assert synth.clip_lengths(0.35, 10) == [10.0, 10.0, 1.0]


def test_main_writes_the_layout(tmp_path, monkeypatch):
    import OpenImageIO as oiio
    import soundfile as sf
    out = tmp_path / "synth"
    argv = ["--out", str(out), "--speakers", "2", "--minutes", "0.2", "--seed", "0",
            "--size", "32", "--clip-seconds", "6"]
    monkeypatch.setenv("ANGIE_SYNTH_WORKERS", "2")
    assert synth.main(argv) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["format"] == "angie-synth" and man["fps"] == 25.0 and man["size"] == 32
    assert len(man["clips"]) == 4 and len(man["speakers"]) == 2
    for c in man["clips"]:
        d = out / c["dir"]
        assert d == out / f"speaker_{c['speaker']}" / f"clip_{c['clip']}"
        frames = sorted(os.listdir(d / "frames"))
        assert len(frames) == 150 == c["n_frames"]
        assert frames[0] == "000001.png" and frames[-1] == "000150.png"
        inp = oiio.ImageInput.open(str(d / "frames" / "000001.png"))
        spec = inp.spec()
        assert (spec.width, spec.height, spec.nchannels) == (32, 32, 3)
        assert spec.format == oiio.TypeDesc("uint8")
        inp.close()
        info = sf.info(str(d / "audio.wav"))
        assert (info.samplerate, info.channels, info.subtype, info.frames) == (16000, 1, "PCM_16",
                                                                               96000)
        meta = json.loads((d / "meta.json").read_text())
        assert meta["fps"] == 25.0 and meta["n_frames"] == 150
        assert len(meta["joints"]) == 150 and len(meta["joints"][0]) == len(meta["joint_names"])
        assert meta["beats"] and meta["pauses"] and meta["style"]["name"]
    # the files are the same whatever the number of workers, and match render_clip
    png = (out / "speaker_1" / "clip_1" / "frames" / "000100.png").read_bytes()
    wav = (out / "speaker_1" / "clip_1" / "audio.wav").read_bytes()
    monkeypatch.setenv("ANGIE_SYNTH_WORKERS", "1")
    assert synth.main(argv) == 0
    assert (out / "speaker_1" / "clip_1" / "frames" / "000100.png").read_bytes() == png
    assert (out / "speaker_1" / "clip_1" / "audio.wav").read_bytes() == wav
    c = man["clips"][3]
    assert c["look"] == synth.TRAIN_LOOKS[1 + 1 * 2]       # look (i + j * speakers) of the pool
    _, frames, _ = synth.render_clip(synth.speaker_style(1), c["seed"], 6.0, 25, 32, look=c["look"])
    inp = oiio.ImageInput.open(str(out / "speaker_1" / "clip_1" / "frames" / "000100.png"))
    assert np.array_equal(inp.read_image(format="uint8"), frames[99])
    inp.close()


def test_main_rejects_bad_input(tmp_path, capsys):
    assert synth.main(["--out", str(tmp_path / "x"), "--speakers", "0"]) == 2
    assert "--speakers" in capsys.readouterr().err
    assert synth.main(["--out", str(tmp_path / "x"), "--minutes", "0"]) == 2
    assert synth.main(["--out", str(tmp_path / "x"), "--size", "8"]) == 2
