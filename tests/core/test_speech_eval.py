"""eval-speech's measures (core/lab/speech_eval.py): pauses found in the audio, speeds split
by them, the ratios of the summary, and the refusal without the speech synthesizers."""
import numpy as np
import pytest

from core.errors import AngieInputError
from core.lab import speech_eval as S


def _tone_with_gaps(sr=16000):
    """1 s tone, 0.6 s silence, 1 s tone, 0.2 s silence, 1 s tone (3.8 s)."""
    t = np.arange(sr) / sr
    tone = (0.3 * np.sin(2 * np.pi * 220 * t)).astype(np.float32)
    gap = lambda s: np.zeros(int(s * sr), np.float32)  # noqa: E731
    return np.concatenate([tone, gap(0.6), tone, gap(0.2), tone])


def test_pause_mask_finds_long_pauses_only():
    sr, fps = 16000, 25.0
    w = _tone_with_gaps(sr)
    n = int(len(w) / sr * fps)
    m = S.pause_mask(w, sr, n, fps)
    assert m[25:40].all()                 # the 0.6 s gap (frames 25..39)
    assert not m[:25].any() and not m[40:65].any()
    assert not m[65:70].any()             # the 0.2 s gap is shorter than PAUSE_MIN_S
    assert m.sum() == 15


def test_speeds_split_by_pauses_and_summarise_the_ratios():
    n = 100
    pauses = np.zeros(n, bool)
    pauses[40:60] = True
    track = np.zeros((n, 2, 2))
    step = np.where(pauses, 0.001, 0.004)        # moves 4x faster in speech
    track[:, :, 0] = np.cumsum(step)[:, None]
    sp, pa = S.speeds(track, pauses)
    assert np.allclose(sp[1:-1].mean(), 0.4, atol=0.02) and np.allclose(pa, 0.1)
    clip = {"regions": (sp, pa)}
    half = {"regions": (sp / 2, pa)}
    out = S.summarise({"train voices": [clip], "unheard synthesizers": [half]})
    assert out["train voices"]["regions"]["speech_pause_ratio"] == pytest.approx(sp.mean() / 0.1)
    assert out["unheard synthesizers"]["regions"]["unheard_speed_ratio"] == pytest.approx(0.5)
    assert out["train voices"]["regions"]["unheard_speed_ratio"] == pytest.approx(1.0)


def test_without_the_synthesizers_it_says_which_package(monkeypatch, tmp_path):
    from core.lab import synth_speech
    monkeypatch.setattr(synth_speech.shutil, "which", lambda tool: None)
    with pytest.raises(AngieInputError, match="apt-get install espeak-ng flite"):
        S.make_unheard(str(tmp_path))


def test_a_bad_decoding_is_refused_before_the_model_loads(tmp_path):
    args = ["--model", str(tmp_path / "absent.safetensors"), "--image", "x.png", "--data", "d",
            "--out", str(tmp_path / "o"), "--sampling", "sample"]
    with pytest.raises(AngieInputError, match="--temperature must be above 0"):
        S.main(args + ["--temperature", "0"])
    with pytest.raises(AngieInputError, match="--top-k must be at least 1"):
        S.main(args + ["--top-k", "0"])
    assert not (tmp_path / "o").exists()
