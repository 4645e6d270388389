"""Version 4 of the synthetic speaker: real synthesized speech (espeak-ng, flite), the
timeline detected in it, augmentation, and the train / unheard voice split."""
import json
import shutil

import numpy as np
import pytest

from core.errors import AngieInputError
from core.lab import synth, synth_speech

SR = synth.SAMPLE_RATE
TOL = 0.06          # an onset is found when a detected one lies within 60 ms


def _matched(found, true, tol=TOL) -> int:
    """Number of one-to-one pairs (nearest first) of found and true times within tol."""
    pairs = sorted((abs(f - t), i, j) for i, f in enumerate(found) for j, t in enumerate(true)
                   if abs(f - t) <= tol)
    used_f, used_t = set(), set()
    for _d, i, j in pairs:
        if i not in used_f and j not in used_t:
            used_f.add(i)
            used_t.add(j)
    return len(used_f)


def _v3_speech(speaker, seed, seconds):
    """Version 3's audio and the timeline it was made from."""
    style = synth.speaker_style(speaker)
    ss = np.random.SeedSequence(seed).spawn(5)
    tl = synth._timeline(style, np.random.default_rng(ss[0]), seconds)
    audio, _ = synth._synth_audio(style, tl, int(round(seconds * SR)), np.random.default_rng(ss[1]))
    return audio, tl


def test_detector_finds_the_syllables_of_version_3():
    """On version 3's own speech, whose syllable onsets and stresses are known: the
    detected onsets and stressed beats match the true ones within 60 ms, and the phrases
    (pauses) are found.  Measured here (4 speakers x 2 seeds, 12 s each, pooled): onsets
    precision 1.00 (265 of 265), recall 0.94 (265 of 282; nearly all misses are version
    3's unvoiced syllables, a noise band above 3 kHz that carries no vowel); stressed beats
    precision 0.97 (84 of 87), recall 0.76 (84 of 110: the detector stresses about one
    syllable in three, the speakers one in two to five); every phrase, its edges within
    17 ms."""
    n = {"found": 0, "true": 0, "hit": 0, "b_found": 0, "b_true": 0, "b_hit": 0}
    for speaker in range(4):
        for seed in (1, 2):
            audio, tl = _v3_speech(speaker, seed, 12.0)
            det, art = synth_speech.detect_timeline(audio, SR)
            on = [s["onset"] for s in det["syllables"]]
            true = [s["onset"] for s in tl["syllables"]]
            n["found"] += len(on)
            n["true"] += len(true)
            n["hit"] += _matched(on, true)
            n["b_found"] += len(det["beats"])
            n["b_true"] += len(tl["beats"])
            n["b_hit"] += _matched(det["beats"], tl["beats"])
            assert len(det["phrases"]) == len(tl["phrases"]), (speaker, seed)
            edges = np.abs(np.subtract(det["phrases"], tl["phrases"]))
            assert edges.max() < 0.05, (speaker, seed, edges.max())
            assert art.shape == audio.shape and art.max() > 0.5
            t = np.arange(len(audio)) / SR
            for a, b in det["pauses"]:          # the mouth is shut in the pauses
                assert art[(t >= a) & (t < b)].max(initial=0.0) < 1e-6
    precision, recall = n["hit"] / n["found"], n["hit"] / n["true"]
    b_precision, b_recall = n["b_hit"] / n["b_found"], n["b_hit"] / n["b_true"]
    assert precision > 0.92 and recall > 0.85, n
    assert b_precision > 0.85 and b_recall > 0.65, n
    # the stresses are the loud, long syllables: a random third of the onsets would
    # match far fewer of the true beats
    rng = np.random.default_rng(0)
    audio, tl = _v3_speech(0, 1, 12.0)
    det, _ = synth_speech.detect_timeline(audio, SR)
    on = [s["onset"] for s in det["syllables"]]
    rand = rng.choice(on, len(det["beats"]), replace=False)
    assert _matched(det["beats"], tl["beats"]) > _matched(rand, tl["beats"]) + 3


def test_detector_on_silence_and_known_pauses():
    """Digital silence has no syllables; a pause given as known is a phrase break even
    where the sound goes on."""
    tl, art = synth_speech.detect_timeline(np.zeros(SR * 2, np.float32), SR)
    assert tl["syllables"] == [] and tl["beats"] == [] and tl["phrases"] == []
    assert tl["pauses"] == [[0.0, 2.0]] and not art.any()
    audio, _ = _v3_speech(1, 3, 4.0)
    det, _ = synth_speech.detect_timeline(audio, SR)
    a, b = det["phrases"][0]
    mid = 0.5 * (a + b)
    cut, _ = synth_speech.detect_timeline(audio, SR, known_pauses=[[mid - 0.05, mid + 0.05]])
    assert len(cut["phrases"]) == len(det["phrases"]) + 1
    assert any(abs(p[1] - (mid - 0.05)) < 0.011 for p in cut["phrases"])


@pytest.fixture(scope="module")
def v4():
    """Two 3.5 s clips of speaker 1 at 64 px, the same seed, and one of another seed."""
    return [synth.render_clip(1, s, 3.5, 25, 64, version=4) for s in (8, 8, 9)]


def test_v4_clip_renders_real_speech(v4):
    (a1, f1, m1), (a2, f2, m2), (a3, f3, m3) = v4
    assert a1.dtype == np.float32 and a1.shape == (56000,)
    assert f1.shape == (88, 64, 64, 3) and f1.dtype == np.uint8
    assert m1["version"] == 4 and m1["joint_names"] == list(synth.JOINTS_V3)
    assert np.asarray(m1["joints"]).shape == (88, len(synth.JOINTS_V3))
    assert np.asarray(m1["joints_2d"]).shape == (88, len(synth.POINTS), 2)
    # deterministic for the seed, another seed another clip
    assert a1.tobytes() == a2.tobytes() and f1.tobytes() == f2.tobytes()
    assert np.array_equal(m1["joints"], m2["joints"]) and m1["voice"] == m2["voice"]
    assert a1.tobytes() != a3.tobytes() and m1["augmentation"] != m3["augmentation"]
    for m in (m1, m3):
        v = m["voice"]
        assert v["name"] in synth.TRAIN_VOICES and m["voice_split"] == "train"
        assert m["sentences"] and all(s in synth_speech.SENTENCES[v["language"]] for s in m["sentences"])
        aug = m["augmentation"]
        assert -12.0 <= aug["gain_db"] <= 0.0 and 20.0 <= aug["noise"]["snr_db"] <= 50.0
        assert 0.1 <= aug["reverb"]["rt60_s"] <= 0.6 and aug["eq"]["kind"] in ("low_shelf", "high_shelf", "tilt")
        assert aug["resample_hz"] in (None, 8000, 11025, 12000)
        # the timeline is that of the sound: syllables in the phrases, strokes on them,
        # the inserted pauses are pauses
        assert m["beats"] and set(m["stressed_onsets"]) <= set(m["syllable_onsets"])
        for on in m["syllable_onsets"]:
            assert any(a - 1e-6 <= on < b for a, b in m["phrases"])
        for a, b in m["inserted_pauses"]:
            assert not any(pa < b - 0.02 and a + 0.02 < pb for pa, pb in m["phrases"])
    # the augmented sound is much quieter in the pause interiors than in the phrases
    t = np.arange(len(a1)) / SR
    speech = np.zeros(len(a1), bool)
    quiet = np.zeros(len(a1), bool)
    for a, b in m1["phrases"]:
        speech |= (t >= a) & (t < b)
    for a, b in m1["pauses"]:
        quiet |= (t >= a + 0.6) & (t < b - 0.05)
    if quiet.any():
        assert 10 * np.log10(np.mean(a1[speech] ** 2) / np.mean(a1[quiet] ** 2)) > 15


def test_v4_voices_habits_and_the_split(tmp_path, monkeypatch):
    """`--voices unheard` never speaks with a training voice; a speaker keeps its base
    voice in most clips; the manifest records the split; each clip's meta its voice."""
    import soundfile as sf
    assert len(synth_speech.SENTENCES["en"]) >= 40
    assert len(set(synth_speech.SENTENCES["en"])) == len(synth_speech.SENTENCES["en"])
    assert not set(synth.TRAIN_VOICES) & set(synth.UNHEARD_VOICES)
    assert set(synth.VOICE_SETS["all"]) == set(synth.TRAIN_VOICES) | set(synth.UNHEARD_VOICES)
    for pool_name in ("train", "unheard"):
        pool = synth.VOICE_SETS[pool_name]
        for speaker in range(6):
            habit = synth_speech.speaker_habit(synth.speaker_style(speaker), speaker, pool)
            rng = np.random.default_rng(speaker)
            drawn = [synth_speech.draw_voice(habit, pool, rng) for _ in range(200)]
            assert {d["name"] for d in drawn} <= set(pool)
            assert np.mean([d["name"] == habit["base"] for d in drawn]) > 0.6
            assert len({d["wpm"] for d in drawn}) > 5
    out = tmp_path / "u"
    monkeypatch.setenv("ANGIE_SYNTH_WORKERS", "2")
    assert synth.main(["--out", str(out), "--speakers", "3", "--minutes", "0.1", "--size", "32",
                       "--clip-seconds", "3", "--version", "4", "--voices", "unheard"]) == 0
    man = json.loads((out / "manifest.json").read_text())
    assert man["version"] == 4 and man["voices"] == "unheard"
    assert man["voice_names"] == list(synth.UNHEARD_VOICES)
    assert man["train_voices"] == list(synth.TRAIN_VOICES)
    assert man["unheard_voices"] == list(synth.UNHEARD_VOICES)
    assert len(man["clips"]) == 6
    for c in man["clips"]:
        meta = json.loads((out / c["meta"]).read_text())
        assert c["voice"] == meta["voice"]["name"] in synth.UNHEARD_VOICES
        assert meta["voice_split"] == "unheard" and meta["voices"] == "unheard"
        assert {"eq", "reverb", "resample_hz", "gain_db", "noise"} <= set(meta["augmentation"])
        assert sf.info(str(out / c["audio"])).frames == 48000
        assert len(meta["joints"]) == meta["n_frames"] == 75
    # speaker i's base voice is voice i of the pool
    bases = {c["speaker"]: synth.UNHEARD_VOICES[c["speaker"]] for c in man["clips"]}
    assert np.mean([c["voice"] == bases[c["speaker"]] for c in man["clips"]]) >= 0.5
    # the files do not depend on the number of workers
    wav = (out / "speaker_2" / "clip_1" / "audio.wav").read_bytes()
    monkeypatch.setenv("ANGIE_SYNTH_WORKERS", "1")
    assert synth.main(["--out", str(out), "--speakers", "3", "--minutes", "0.1", "--size", "32",
                       "--clip-seconds", "3", "--version", "4", "--voices", "unheard"]) == 0
    assert (out / "speaker_2" / "clip_1" / "audio.wav").read_bytes() == wav


def test_v4_speaks_other_languages_with_their_sentences():
    _a, _f, m = synth.render_clip(0, 4, 3.0, 25, 32, version=4, voice="espeak-ng:de+m6")
    assert m["voice"]["language"] == "de" and m["voice_split"] == "unheard"
    assert all(s in synth_speech.SENTENCES["de"] for s in m["sentences"])
    _a, _f, m = synth.render_clip(0, 4, 3.0, 25, 32, version=4, voice="flite:slt")
    assert m["voice"]["engine"] == "flite" and m["voice"]["language"] == "en"
    with pytest.raises(AngieInputError, match="espeak-ng:VOICE"):
        synth.render_clip(0, 4, 3.0, 25, 32, version=4, voice="festival:kal")


def test_v4_refuses_without_espeak_ng(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(shutil, "which", lambda name, *a, **k: None)
    out = tmp_path / "x"
    assert synth.main(["--out", str(out), "--version", "4", "--minutes", "0.05",
                       "--clip-seconds", "3", "--size", "32"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "apt-get install espeak-ng flite" in err
    assert not out.exists()
    with pytest.raises(AngieInputError, match="apt-get install espeak-ng flite"):
        synth.render_clip(0, 1, 2.0, 25, 32, version=4)
    # versions 2 and 3 need neither
    assert synth.render_clip(0, 1, 1.0, 25, 32, version=3)[0].shape == (16000,)
