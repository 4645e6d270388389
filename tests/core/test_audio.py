"""core.audio: decoding real files, MFCC windows, the 426-d onset feature, alignment."""
import math
import os
import sys

import numpy as np
import pytest
import soundfile as sf

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))

from core import audio as A  # noqa: E402
from core.config import AudioConfig  # noqa: E402
from core.errors import AngieInputError  # noqa: E402

SR = 16000
CFG = AudioConfig()
FPS = 25
CLICK_T = np.arange(0.3, 5.8, 0.5)          # clicks every 0.5 s
CLICK_DUR = 6.0


def _click_track():
    y = np.zeros(int(SR * CLICK_DUR), np.float32)
    burst = (0.9 * np.random.default_rng(0).uniform(-1, 1, 16)).astype(np.float32)  # 1 ms
    for t in CLICK_T:
        i = int(round(t * SR))
        y[i:i + burst.size] = burst
    return y


@pytest.fixture(scope="module")
def clicks():
    y = _click_track()
    an = A.onset_analysis(y, CFG)
    n = A.n_video_frames(A.audio_duration(y), FPS)
    return y, an, n, A._onset_matrix(an, n, float(FPS), CFG)


def _near(a, b, tol):
    """Every element of a is within tol of some element of b."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    return np.all(np.min(np.abs(a[:, None] - b[None, :]), axis=1) <= tol + 1e-9)


# ------------------------------------------------------------------ onset feature

def test_onset_dim_and_composition(clicks):
    _, _, n, f = clicks
    assert CFG.onset_dim == 426
    assert f.shape == (n, 426) and f.dtype == np.float32
    assert np.isfinite(f).all()
    chroma, tg, strength, beat, tempo = (f[:, :12], f[:, 12:396], f[:, 396], f[:, 397],
                                         f[:, 398:])
    assert chroma.min() >= 0 and chroma.max() <= 1 + 1e-5
    assert tg.max() <= 1 + 1e-5
    assert strength.min() >= 0
    assert set(np.unique(beat)) <= {0.0, 1.0}
    # the soft one-hot sums to 1 where a tempo exists and peaks near 120 BPM
    s = tempo.sum(1)
    assert np.allclose(s[s > 0], 1, atol=1e-4) and (s > 0).mean() > 0.9
    bins = np.geomspace(40, 320, 28)
    peak_bpm = bins[np.bincount(tempo[s > 0].argmax(1)).argmax()]
    assert 100 < peak_bpm < 145


def test_click_track_onsets_and_beats_on_the_clicks(clicks):
    _, an, n, f = clicks
    click_frames = np.round(CLICK_T * FPS)
    strength = f[:, 396]
    peaks = [i for i in range(1, n - 1)
             if strength[i] > 0.3 and strength[i] >= strength[i - 1] and strength[i] >= strength[i + 1]]
    assert _near(peaks, click_frames, 1)
    assert _near(click_frames, peaks, 1)                  # every click has its peak
    beat_frames = np.nonzero(f[:, 397])[0]
    assert len(beat_frames) >= len(CLICK_T) - 2           # beat_track trims the ends
    assert _near(beat_frames, click_frames, 1)
    # seconds, for the metrics
    y = _click_track()
    beats = A.detect_beats(y, CFG)
    onsets = A.onset_times(y, CFG)
    assert len(beats) >= len(CLICK_T) - 2
    assert _near(beats, CLICK_T, 1 / FPS)
    assert _near(onsets, CLICK_T, 1 / FPS) and _near(CLICK_T, onsets, 1 / FPS)
    np.testing.assert_allclose(beats, an["beat_times"])


def test_beats_survive_low_frame_rate(clicks):
    _, an, _, _ = clicks
    for fps in (5, 2):
        n = A.n_video_frames(CLICK_DUR, fps)
        f = A._onset_matrix(an, n, float(fps), CFG)
        marked = np.nonzero(f[:, 397])[0]
        expect = np.unique(np.clip(np.floor(an["beat_times"] * fps + 0.5), 0, n - 1))
        np.testing.assert_array_equal(marked, expect)


def test_silence_gives_zeros_and_no_nan():
    y = np.zeros(3 * SR, np.float32)
    n = A.n_video_frames(3.0, FPS)
    feats = A.extract(y, n, FPS, CFG)
    assert feats.onset.shape == (n, 426) and feats.mfcc.shape == (n, 28, 12)
    assert np.isfinite(feats.onset).all() and np.isfinite(feats.mfcc).all()
    assert not feats.onset[:, 396:398].any()              # onset strength and beat
    assert not feats.onset.any()
    assert np.abs(feats.mfcc).max() < 1e-4                # constant log-mel -> cepstra 0
    assert A.detect_beats(y, CFG).size == 0
    assert A.onset_times(y, CFG).size == 0


def test_quiet_noise_has_no_nan():
    y = (1e-4 * np.random.default_rng(1).standard_normal(2 * SR)).astype(np.float32)
    y[: SR // 2] = 0
    f = A.onset_features(y, 50, FPS, CFG)
    assert np.isfinite(f).all()


@pytest.mark.parametrize("fps", [24, 25, 30, 60, 24000 / 1001])
def test_lengths_follow_video_frames(fps):
    dur = 2.37
    y = (0.1 * np.random.default_rng(2).standard_normal(int(dur * SR))).astype(np.float32)
    n = A.n_video_frames(A.audio_duration(y), fps)
    assert n == math.ceil(len(y) / SR * fps - 1e-6)
    assert (n - 1) / fps < len(y) / SR <= n / fps + 1e-9
    feats = A.extract(y, n, fps, CFG)
    assert feats.mfcc.shape == (n, 28, 12) and feats.onset.shape == (n, CFG.onset_dim)
    assert feats.onset.shape[1] == 426
    assert A.extract(y, None, fps, CFG).n_frames == n


def test_n_video_frames():
    assert A.n_video_frames(4.0, 25) == 100
    assert A.n_video_frames(4.0 + 1e-9, 25) == 100
    assert A.n_video_frames(4.001, 25) == 101
    assert A.n_video_frames(0.0, 25) == 1
    assert A.n_video_frames(1001 / 24000 * 10, 24000 / 1001) == 10
    with pytest.raises(AngieInputError):
        A.n_video_frames(1.0, 0)


# ------------------------------------------------------------------ MFCC

def test_mfcc_shape_and_rate():
    y = (0.1 * np.random.default_rng(3).standard_normal(SR)).astype(np.float32)
    m = A.mfcc(y, CFG)
    assert m.shape == (101, 12) and m.dtype == np.float32


def test_mfcc_matches_librosa():
    import librosa
    y = (0.1 * np.random.default_rng(4).standard_normal(SR + 77)).astype(np.float32)
    mel = librosa.feature.melspectrogram(y=y, sr=SR, n_fft=512, win_length=400, hop_length=160,
                                         n_mels=26, center=True)
    ref = librosa.feature.mfcc(S=librosa.power_to_db(mel, top_db=None), n_mfcc=13)[1:].T
    np.testing.assert_allclose(A.mfcc(y, CFG), ref, atol=1e-3)


def test_psf_mfcc_matches_python_speech_features():
    """The "psf" variant is python_speech_features 0.6's mfcc (the supplement's numbers
    are its defaults), to float32 precision, across a block boundary (2048 frames) and
    through digital silence (its eps floor)."""
    import python_speech_features as psf
    from python_speech_features.sigproc import preemphasis
    cfg = AudioConfig(mfcc="psf")
    rng = np.random.default_rng(5)
    for n in (300, 401, 16077, 16000 * 21 + 33):
        y = (0.1 * rng.standard_normal(n)).astype(np.float32)
        y[n // 3:n // 3 + 4000] = 0.0
        ref = psf.mfcc(y.astype(np.float64), SR)          # its defaults: 25 ms, 10 ms, 13, 26, 512
        got = A.psf_mfcc(y, cfg)
        assert got.shape == ref.shape and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-4)
        # mfcc(): win // 2 zeros in front (frame i centred at i * 10 ms), 1 + n // hop
        # frames, the energy and c1..c11
        nt = 1 + n // 160
        e = preemphasis(np.concatenate([np.zeros(200), y.astype(np.float64)]), 0.97)
        e = np.concatenate([e, np.zeros((nt - 1) * 160 + 400 - len(e))])
        ref_c = psf.mfcc(e, SR, preemph=0)[:nt, :12]
        np.testing.assert_allclose(A.mfcc(y, cfg), ref_c, rtol=0, atol=1e-4)
    # the default variant (what the shipped model was trained on) is not that one
    y = (0.1 * rng.standard_normal(SR)).astype(np.float32)
    assert np.abs(A.mfcc(y, CFG) - A.mfcc(y, cfg)).max() > 1.0


def test_mfcc_windows_are_centred():
    t0 = 1.0
    y = np.zeros(int(2.0 * SR), np.float32)
    tt = np.arange(len(y)) / SR
    y[tt >= t0] = 0.5 * np.sin(2 * np.pi * 1000 * tt[tt >= t0])
    n = A.n_video_frames(2.0, FPS)
    w = A.mfcc_windows(y, n, FPS, CFG)
    assert w.shape == (n, 28, 12) and w.dtype == np.float32
    n0 = int(round(t0 * FPS))
    energy = np.abs(w[n0]).sum(1)
    assert energy[14 - 5] < 1e-3 and energy[14 + 5] > 1.0   # the change is at the centre
    assert np.abs(w[n0 - 5]).max() < 1e-3                   # wholly before the change
    assert (np.abs(w[n0 + 5]).sum(1) > 1.0).all()           # wholly after
    m = A.mfcc(y, CFG)
    np.testing.assert_array_equal(w[n0, 14], m[int(round(n0 / FPS * 100))])
    # edges repeat the first and last MFCC frames
    np.testing.assert_array_equal(w[0, :14], np.repeat(m[:1], 14, 0))
    np.testing.assert_array_equal(w[-1, -1], m[-1])


def test_pool_to_codes():
    f = np.arange(20, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)
    p = A.pool_to_codes(f, 8)
    assert p.shape == (3, 3)
    np.testing.assert_allclose(p[:, 0], [3.5, 11.5, (16 + 17 + 18 + 19 * 5) / 8])
    assert A.pool_to_codes(f[:16]).shape == (2, 3)


# ------------------------------------------------------------------ loading

def _tone(sr, dur, ch=1):
    t = np.arange(int(sr * dur)) / sr
    y = 0.5 * np.sin(2 * np.pi * 440 * t)
    return np.stack([y] * ch, 1) if ch > 1 else y


@pytest.mark.parametrize("name,sr,ch,fmt,subtype", [
    ("a8k.wav", 8000, 1, "WAV", "PCM_16"),
    ("a48k.wav", 48000, 1, "WAV", "PCM_16"),
    ("stereo.wav", 44100, 2, "WAV", "PCM_16"),
    ("pcm24.wav", 22050, 1, "WAV", "PCM_24"),
    ("pcmu8.wav", 11025, 1, "WAV", "PCM_U8"),
    ("float.wav", 16000, 1, "WAV", "FLOAT"),
    ("a.flac", 44100, 2, "FLAC", "PCM_16"),
    ("a.ogg", 32000, 1, "OGG", "VORBIS"),
])
def test_load_formats(tmp_path, name, sr, ch, fmt, subtype):
    dur = 1.5
    p = tmp_path / name
    sf.write(str(p), _tone(sr, dur, ch), sr, format=fmt, subtype=subtype)
    y = A.load_audio(p)
    assert y.dtype == np.float32 and y.ndim == 1
    assert abs(len(y) / SR - dur) <= 0.01 * dur
    assert np.isfinite(y).all() and 0.3 < np.abs(y).max() < 0.7


def test_load_mp3(tmp_path):
    p = tmp_path / "a.mp3"
    sf.write(str(p), _tone(44100, 1.5), 44100, format="MP3")   # libsndfile >= 1.1 writes MP3
    y = A.load_audio(p)
    assert y.dtype == np.float32 and abs(len(y) / SR - 1.5) < 0.1


def test_load_m4a_through_pyav(tmp_path):
    av = pytest.importorskip("av")
    p = tmp_path / "a.m4a"
    sr, dur = 44100, 1.5
    x = _tone(sr, dur).astype(np.float32)
    with av.open(str(p), "w") as c:
        s = c.add_stream("aac", rate=sr, layout="mono")
        for i in range(0, len(x), 1024):
            fr = av.AudioFrame.from_ndarray(x[None, i:i + 1024], format="fltp", layout="mono")
            fr.sample_rate = sr
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    y = A.load_audio(p)
    assert y.dtype == np.float32 and abs(len(y) / SR - dur) < 0.1
    rms = float(np.sqrt(np.mean(y[SR // 4: -SR // 4] ** 2)))
    assert abs(rms - 0.5 / np.sqrt(2)) < 0.05


def test_stereo_downmix_is_mean(tmp_path):
    t = np.arange(SR) / SR
    left = 0.6 * np.sin(2 * np.pi * 300 * t)
    right = 0.2 * np.sin(2 * np.pi * 700 * t + 1.0)
    p = tmp_path / "lr.wav"
    sf.write(str(p), np.stack([left, right], 1), SR, subtype="FLOAT")
    y = A.load_audio(p)
    np.testing.assert_allclose(y, (left + right) / 2, atol=1e-6)


def test_max_seconds(tmp_path):
    p = tmp_path / "long.wav"
    sf.write(str(p), _tone(SR, 3.0), SR)
    assert len(A.load_audio(p, max_seconds=5)) == 3 * SR
    with pytest.raises(AngieInputError) as e:
        A.load_audio(p, max_seconds=2)
    msg = str(e.value)
    assert "long.wav" in msg and "3.0" in msg and "2.0" in msg and "\n" not in msg


def _expect_input_error(p):
    with pytest.raises(AngieInputError) as e:
        A.load_audio(p)
    msg = str(e.value)
    assert os.path.basename(str(p)) in msg and "\n" not in msg and msg.strip() == msg
    return msg


def test_bad_inputs(tmp_path):
    assert "does not exist" in _expect_input_error(tmp_path / "missing.wav")
    d = tmp_path / "folder.wav"
    d.mkdir()
    assert "folder" in _expect_input_error(d)
    t = tmp_path / "notes.wav"
    t.write_text("this is a text file, not audio\n" * 20)
    _expect_input_error(t)
    z = tmp_path / "zero.wav"
    sf.write(str(z), np.zeros(0, np.float32), SR)
    assert "contains no samples" in _expect_input_error(z)
    e = tmp_path / "empty.wav"
    e.write_bytes(b"")
    _expect_input_error(e)
    g = tmp_path / "noise.mp3"
    g.write_bytes(np.random.default_rng(5).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    _expect_input_error(g)


def test_truncated_wav(tmp_path):
    full = tmp_path / "full.wav"
    sf.write(str(full), _tone(SR, 2.0), SR, subtype="PCM_16")
    data = full.read_bytes()
    for name, cut in [("header_only.wav", 44), ("half.wav", len(data) // 2), ("odd.wav", 1001),
                      ("stub.wav", 20)]:
        p = tmp_path / name
        p.write_bytes(data[:cut])
        try:
            y = A.load_audio(p)
        except AngieInputError as e:
            assert name in str(e) and "\n" not in str(e)
            continue
        expect = (cut - 44) // 2
        assert y.dtype == np.float32 and abs(len(y) - expect) <= 2, (name, len(y), expect)


def test_blocked_chroma_agrees_with_the_whole_file(monkeypatch):
    """Issue 19: the chromagram of long audio is computed in blocks with margins.  Short
    audio is one block (exactly librosa's result); in blocks (10 s here, to keep the test
    short) every frame agrees with the whole-file chromagram within float error."""
    import librosa

    from helpers import speechlike
    audio_mod, cfg = A, CFG
    w = speechlike(40.0)

    def whole(y):
        return np.nan_to_num(librosa.feature.chroma_cqt(y=y, sr=16000, hop_length=cfg.onset_hop, tuning=0.0,
                                                        n_chroma=cfg.n_chroma).astype(np.float32))
    short = w[:16000 * 5]
    assert np.array_equal(audio_mod._chroma(short, cfg), whole(short))
    monkeypatch.setattr(audio_mod, "_CHROMA_BLOCK_S", 10.0)
    got, ref = audio_mod._chroma(w, cfg), whole(w)
    assert got.shape == ref.shape
    assert np.abs(got - ref).max() < 1e-4


def test_onset_codes_in_blocks_equal_pooling_the_whole_matrix(monkeypatch):
    """Issue 19: motion_inputs pools the onset feature block by block; the codes are the
    same numbers as pool_to_codes of the whole matrix (one block and several)."""
    from helpers import speechlike
    w = speechlike(6.0)
    n = 151                                   # not a multiple of the code length
    ref = A.pool_to_codes(A.onset_features(w, n, FPS, CFG), 8)
    an = A.onset_analysis(w, CFG)
    assert np.array_equal(A.onset_codes(w, n, FPS, CFG, 8, _analysis=an), ref)
    monkeypatch.setattr(A, "_CODE_BLOCK_FRAMES", 20)      # blocks of 16 frames: 2 codes
    assert np.array_equal(A.onset_codes(w, n, FPS, CFG, 8, _analysis=an), ref)


def _small_blocks(monkeypatch):
    """Every block of the streamed feature path far smaller than its default, so that
    seconds of audio cross many block boundaries."""
    monkeypatch.setattr(A, "_DECODE_BLOCK", 5000)
    monkeypatch.setattr(A, "_BLOCK_FRAMES", 256)
    monkeypatch.setattr(A, "_ENV_CACHE_FRAMES", 64)         # the second pass recomputes
    monkeypatch.setattr(A, "_TEMPO_WHOLE_FRAMES", 64)       # the tempo mean summed by blocks
    monkeypatch.setattr(A, "_CODE_BLOCK_FRAMES", 64)
    monkeypatch.setattr(A, "_CHROMA_BLOCK_S", 4.0)


@pytest.mark.parametrize("rate,channels,fmt", [(16000, 1, "WAV"), (48000, 2, "WAV"), (22050, 1, "OGG"),
                                               (16000, 2, "FLAC")])
def test_block_reader_reads_the_samples_of_load_audio(tmp_path, monkeypatch, rate, channels, fmt):
    """Issue 19: open_audio's block reader (in place for a WAV/FLAC at 16 kHz, else
    decoded, averaged, resampled by soxr's stream into a temporary file) gives
    load_audio's samples exactly, read in any segments, with zeros past the end."""
    from helpers import speechlike
    y = speechlike(7.0, rate)
    data = np.stack([y, 0.5 * y[::-1]], 1)[:, :channels]
    data[100, 0] = np.nan if fmt == "WAV" and channels == 2 else data[100, 0]
    p = str(tmp_path / f"a.{fmt.lower()}")
    sf.write(p, data, rate, format=fmt, subtype="FLOAT" if fmt == "WAV" and channels == 2 else None)
    monkeypatch.setattr(A, "_DECODE_BLOCK", 5000)
    whole = A.load_audio(p, SR, max_seconds=60)
    with A.open_audio(p, SR, max_seconds=60, whole_seconds=0) as r:
        assert isinstance(r, A.AudioReader) and r.n == whole.size
        assert (r._sf is not None) == (rate == SR and fmt != "OGG")
        assert np.array_equal(r.samples(0, r.n), whole)
        for lo, hi in [(-7, 33), (4999, 15001), (r.n - 10, r.n + 20)]:
            ref = np.concatenate([np.zeros(max(0, -lo), np.float32), whole[max(lo, 0):hi],
                                  np.zeros(max(0, hi - r.n), np.float32)])
            assert np.array_equal(r.samples(lo, hi), ref), (lo, hi)
    short = A.open_audio(p, SR, max_seconds=60)              # 7 s: decoded whole
    assert isinstance(short, A.ArrayWave) and np.array_equal(short.wave, whole)
    with pytest.raises(AngieInputError, match="limit of 5.0 s"):
        A.open_audio(p, SR, max_seconds=5, whole_seconds=0)


def test_streamed_features_agree_with_the_whole_file(tmp_path, monkeypatch):
    """Issue 19: motion_inputs on the block reader, with every block small (the
    spectrograms, the envelope's two passes, the tempogram, the tempo's mean, the
    chroma, the codes), against the whole-file features of the same audio: the MFCC
    windows equal, the onset codes within the chroma's 1e-4 (and equal in every channel
    but the chroma's); with one block (the defaults), the same bytes."""
    from core.config import tiny
    from helpers import speechlike, write_wav
    cfg = tiny()
    p = write_wav(tmp_path / "s.wav", speechlike(24.0))
    n = 24 * FPS + 2
    whole = A.load_audio(p, SR)
    ref_m, ref_on = A.features_for(whole, n, cfg)
    ref = A.pool_to_codes(ref_on, cfg.vq.downsample)
    m, codes = A.motion_inputs(A.open_audio(p, SR, whole_seconds=0), n, cfg)
    assert np.array_equal(np.asarray(m), ref_m) and np.array_equal(codes, ref)
    _small_blocks(monkeypatch)
    with A.open_audio(p, SR, whole_seconds=0) as r:
        m, codes = A.motion_inputs(r, n, cfg)
    assert isinstance(m, A.MfccWindows) and m.shape == ref_m.shape
    assert np.allclose(np.asarray(m), ref_m, rtol=0, atol=1e-4)
    assert np.array_equal(m.rows(100, 300), np.asarray(m)[100:300])
    assert codes.shape == ref.shape
    c = cfg.audio.n_chroma
    assert np.abs(codes - ref).max() < 1e-4
    assert np.allclose(codes[:, c:], ref[:, c:], rtol=0, atol=1e-6)


def test_streamed_feature_memory_does_not_grow_with_the_length(tmp_path, monkeypatch):
    """Issue 19: the feature stage on the block reader allocates (tracemalloc) the same
    peak for 16 s as for 48 s of audio, apart from its per-frame outputs (MFCC frames,
    onset codes, the onset-rate vectors); the whole-file computation's wave, tempogram
    and spectrogram add 1.2 MB per 10 s."""
    import tracemalloc

    from core.config import tiny
    from helpers import speechlike, write_wav
    cfg = tiny()
    _small_blocks(monkeypatch)
    warm = write_wav(tmp_path / "warm.wav", speechlike(3.0))       # librosa's caches, numba
    A.motion_inputs(A.open_audio(warm, SR, whole_seconds=0), 3 * FPS, cfg)
    peaks = {}
    for sec in (16, 48):
        p = write_wav(tmp_path / f"s{sec}.wav", speechlike(float(sec)))
        n = sec * FPS + 2
        tracemalloc.start()
        with A.open_audio(p, SR, whole_seconds=0) as r:
            m, codes = A.motion_inputs(r, n, cfg)
        peaks[sec] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        out = m.frames.nbytes + codes.nbytes
        # the onset-rate vectors kept to the end: envelope, strength, chroma, tempo (13 + 14 B)
        L = 1 + r.n // cfg.audio.onset_hop
        peaks[sec] -= out + L * (4 * (2 + cfg.audio.n_chroma) + 13)
        del m, codes
    grow = peaks[48] - peaks[16]
    assert grow < 0.5 * 2**20, peaks           # the whole-file path: 3.8 MB more


def test_psf_mfcc_on_the_block_reader_equals_the_array(tmp_path, monkeypatch):
    """The paper preset's MFCC ("psf") read through the long-audio block reader, with
    small blocks, gives the numbers of the whole array."""
    from core.config import AudioConfig
    from helpers import speechlike, write_wav
    cfg = AudioConfig(mfcc="psf")
    p = write_wav(tmp_path / "s.wav", speechlike(7.0))
    whole = A.mfcc(A.load_audio(p, SR), cfg)
    _small_blocks(monkeypatch)
    with A.open_audio(p, SR, whole_seconds=0) as r:
        streamed = A.mfcc(r, cfg)
    assert streamed.shape == whole.shape and np.allclose(streamed, whole, rtol=0, atol=1e-5)


# ------------------------------------------------------------------ librosa's JIT cache
_FEATURES_IN_A_FRESH_PROCESS = """
import sys, numpy as np
sys.path.insert(0, sys.argv[1])
from core import audio
rng = np.random.default_rng(int(sys.argv[2]))
w = (0.3 * rng.standard_normal(16000 * 5) * (rng.random(16000 * 5) < 0.02)).astype(np.float32)
f = audio.extract(w)
print(float(np.abs(f.onset).sum()) + float(np.abs(f.mfcc).sum()))
"""


def test_processes_compiling_librosas_kernels_at_once_leave_a_sound_cache(tmp_path):
    """Three fresh processes computing features at once on an empty numba cache (a new
    install: `synth` workers, a prepare and a Generate job), then a fourth: every one
    finishes with the same features.  Unguarded, the concurrent compiles left a cache
    that crashed each later process with SIGSEGV (core.audio.jit_ready)."""
    import subprocess
    root = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    run = lambda: subprocess.Popen([sys.executable, "-c", _FEATURES_IN_A_FRESH_PROCESS, root, "1"],  # noqa: E731
                                   env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = [run() for _ in range(3)]
    outs = [p.communicate(timeout=600) + (p.returncode,) for p in first]
    p = run()
    outs.append(p.communicate(timeout=600) + (p.returncode,))
    assert [rc for _, _, rc in outs] == [0, 0, 0, 0], [err[-400:] for _, err, _ in outs]
    assert len({out.strip() for out, _, _ in outs}) == 1
    assert any(f.suffix == ".nbc" for f in (tmp_path / "numba").rglob("*"))   # the cache was used
