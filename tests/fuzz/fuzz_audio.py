#!/usr/bin/env python
"""Fuzz target: the audio loader and the feature extraction.

The first byte picks the file suffix (.wav/.flac/.ogg/.mp3), the rest is the file.
`load_audio(path, 16000, max_seconds=5)`, then `audio.extract` on at most 2 s.
Anything but AngieInputError is a crash, as are non-finite or misshaped results.
Run: python tests/fuzz/fuzz_audio.py [corpus] -max_total_time=60 -timeout=10
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _harness  # noqa: E402
import atheris  # noqa: E402
import numpy as np  # noqa: E402

with atheris.instrument_imports(include=["core"]):
    from core import audio
    from core.config import AudioConfig
    from core.errors import AngieInputError

import seeds  # noqa: E402

CFG = AudioConfig()
WORK = _harness.work_dir("audio")


def test_one_input(data: bytes) -> None:
    suffix, body = seeds.pick(seeds.AUDIO_SUFFIXES, data)
    path = _harness.write_input(WORK, suffix, body)
    try:
        wave = audio.load_audio(path, CFG.sample_rate, max_seconds=5)
    except AngieInputError as e:
        assert "\n" not in str(e) and path in str(e), str(e)
        return
    assert isinstance(wave, np.ndarray) and wave.dtype == np.float32 and wave.ndim == 1, wave
    assert wave.size > 0 and np.isfinite(wave).all()
    assert wave.size <= 5 * CFG.sample_rate + CFG.sample_rate // 10, wave.size   # the limit held
    wave = wave[:2 * CFG.sample_rate]
    feats = audio.extract(wave, None, 25, CFG)
    n = audio.n_video_frames(audio.audio_duration(wave, CFG.sample_rate), 25)
    assert feats.mfcc.shape == (n, CFG.mfcc_window, CFG.n_mfcc), feats.mfcc.shape
    assert feats.onset.shape == (n, CFG.onset_dim), feats.onset.shape
    assert np.isfinite(feats.mfcc).all() and np.isfinite(feats.onset).all()


if __name__ == "__main__":
    _harness.run(test_one_input, "audio")
