"""Audio loading and the two audio features of ANGIE (supplement G).

Details: docs/ARCHITECTURE.md, "core/audio.py".
"""
from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .config import AudioConfig
from .errors import AngieInputError, one_line
from .framerate import NATIVE_FPS

__all__ = [
    "AudioFeatures", "audio_duration", "detect_beats", "extract", "load_audio", "mfcc",
    "mfcc_windows", "psf_mfcc", "n_video_frames", "onset_analysis", "onset_features", "onset_times",
    "pool_to_codes",
]

_EPS = 1e-8
_MAX_AMPLITUDE = 1000.0        # float samples are clipped here (60 dB over full scale)
_SILENCE_PEAK = 1e-5          # below one 16-bit quantisation step: digital silence
_AMIN = 1e-10                  # power floor before the log (librosa's amin)
_TEMPO_MIN_BPM = 40.0
_TEMPO_MAX_BPM = 320.0
_ONSET_STRENGTH_CLIP = 4.0
# onset envelope spectrogram (librosa.onset.onset_strength defaults)
_ENV_N_FFT = 2048
_ENV_N_MELS = 128
_ENV_TOP_DB = 80.0
_BLOCK_FRAMES = 2048           # frames per block in the blocked spectrograms


# ----------------------------------------------------------------------------- loading

def _bad(path: str, what: str, fix: str) -> AngieInputError:
    return AngieInputError(one_line(f"audio file '{path}' {what}; {fix}", None))


_FIX_FORMAT = "choose a WAV, FLAC, OGG, MP3 or M4A file that plays in a media player"


def _header_duration(path: str) -> Optional[float]:
    """Duration in seconds from the header, without decoding; None when unknown."""
    try:
        import soundfile as sf
        info = sf.info(path)
        if info.samplerate > 0 and info.frames >= 0:
            return info.frames / float(info.samplerate)
    except Exception:
        pass
    try:
        import av
        with av.open(path, mode="r") as c:
            if not c.streams.audio:
                return None
            st = c.streams.audio[0]
            if st.duration is not None and st.time_base is not None:
                return float(st.duration * st.time_base)
            if c.duration is not None:
                return c.duration / 1_000_000.0
    except Exception:
        pass
    return None


def _decode_soundfile(path: str):
    """(samples (n, ch) float32, rate) or None when libsndfile cannot read the file."""
    import soundfile as sf
    try:
        data, rate = sf.read(path, dtype="float32", always_2d=True)
    except Exception:
        return None
    return data, int(rate)


def _decode_av(path: str, max_seconds: Optional[float] = None, too_long=None):
    """(mono samples (n,) float32, rate) through PyAV/FFmpeg; raises AngieInputError.

    Frames are converted to packed float ("flt", one plane): PyAV's planar frames of
    more than 8 channels expose a plane too many and `to_ndarray` reads out of bounds
    (a segfault).  Decoding stops with `too_long(seconds)` as soon as more than
    `max_seconds` have been decoded, so a file whose header hides its length is never
    decoded whole into memory."""
    try:
        import av
    except ImportError:  # pragma: no cover - av is a dependency
        raise _bad(path, "cannot be read (not WAV/FLAC/OGG/MP3 and PyAV is not installed)",
                   "convert it to WAV or install the add-on's dependencies") from None
    chunks = []
    rate = None
    try:
        container = av.open(path, mode="r")
    except Exception:
        raise _bad(path, "is not a readable audio file (unknown format or corrupt)",
                   _FIX_FORMAT) from None
    try:
        if not container.streams.audio:
            raise _bad(path, "has no audio stream", "choose a file that contains sound")
        stream = container.streams.audio[0]
        if stream.codec_context is None:       # FFmpeg has no decoder: PyAV would segfault
            raise _bad(path, "uses an audio codec that cannot be decoded", _FIX_FORMAT)
        resampler = av.AudioResampler(format="flt")      # packed; keep layout and rate
        n_done = 0

        def add(f) -> None:
            nonlocal rate, n_done
            rate = rate or f.sample_rate
            ch = max(1, len(f.layout.channels))
            a = np.asarray(f.to_ndarray(), np.float32).reshape(-1)
            a = a[:(a.size // ch) * ch].reshape(-1, ch)
            chunks.append(a.mean(axis=1, dtype=np.float32) if ch > 1 else a[:, 0].copy())
            n_done += a.shape[0]
            if max_seconds is not None and rate and n_done / rate > max_seconds:
                raise too_long(n_done / rate)

        try:
            for frame in container.decode(stream):
                for f in resampler.resample(frame):
                    add(f)
            for f in resampler.resample(None):
                add(f)
        except AngieInputError:
            raise
        except Exception:
            if not chunks:      # nothing decodable; a damaged tail keeps what came before
                raise _bad(path, "is corrupt or truncated and could not be decoded",
                           _FIX_FORMAT) from None
    finally:
        container.close()
    if not chunks or rate is None:
        return np.zeros(0, np.float32), int(rate or 0)
    return np.concatenate(chunks).astype(np.float32, copy=False), int(rate)


def load_audio(path, sr: int = 16000, max_seconds: Optional[float] = None) -> np.ndarray:
    """Decode `path` to a float32 mono wave at `sr` Hz, shape (n,).

    Stereo and multichannel audio is averaged over channels; any sample rate is
    resampled with soxr.  `max_seconds` rejects longer files (checked from the header
    before decoding when the header tells the length, else after decoding)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise _bad(path, "does not exist", "check the path or choose another audio file")
    if os.path.isdir(path):
        raise _bad(path, "is a folder, not an audio file", "choose an audio file inside it")
    if not os.access(path, os.R_OK):
        raise _bad(path, "cannot be read (permission denied)",
                   "check the file's permissions")
    if os.path.getsize(path) == 0:
        raise _bad(path, "is empty (0 bytes)", "choose an audio file that contains sound")

    def too_long(seconds: float) -> AngieInputError:
        return _bad(path, f"is {seconds:.1f} s long, more than the limit of "
                          f"{float(max_seconds):.1f} s",
                    "trim the audio or raise the length limit")

    if max_seconds is not None:
        d = _header_duration(path)
        if d is not None and d > max_seconds:
            raise too_long(d)

    got = _decode_soundfile(path)
    if got is not None:
        data, rate = got
        with np.errstate(invalid="ignore", over="ignore"):      # inf - inf: NaN, zeroed below
            wave = data.mean(axis=1, dtype=np.float64).astype(np.float32) if data.shape[1] > 1 \
                else data[:, 0]
    else:
        wave, rate = _decode_av(path, max_seconds, too_long)

    if wave.size == 0:
        raise _bad(path, "contains no samples", "choose an audio file that contains sound")
    if rate <= 0:
        raise _bad(path, "has an invalid sample rate", _FIX_FORMAT)
    if max_seconds is not None and wave.size / rate > max_seconds:
        raise too_long(wave.size / rate)
    # in place: the decoded wave is ours, and a second copy of an hour is 230 MB
    wave = np.nan_to_num(np.ascontiguousarray(wave, np.float32), nan=0.0, posinf=0.0,
                         neginf=0.0, copy=False)
    # float files may hold any finite value; 1e38 would overflow the resampler to inf/NaN
    np.clip(wave, -_MAX_AMPLITUDE, _MAX_AMPLITUDE, out=wave)
    if rate != sr:
        import librosa
        wave = librosa.resample(wave, orig_sr=rate, target_sr=sr, res_type="soxr_hq")
        wave = np.ascontiguousarray(wave, np.float32)
        if wave.size == 0:
            raise _bad(path, "contains no samples", "choose an audio file that contains sound")
    return wave


def audio_duration(wave: np.ndarray, sr: int = 16000) -> float:
    """Length of `wave` in seconds."""
    return len(wave) / float(sr)


def n_video_frames(duration_s: float, fps) -> int:
    """Number of video frames (frame n shows n / fps) that cover `duration_s` seconds."""
    fps = float(fps)
    if not fps > 0 or not math.isfinite(fps):
        raise AngieInputError(f"frame rate {fps} is not positive; use e.g. 25")
    return max(1, int(math.ceil(float(duration_s) * fps - 1e-6)))


def _check_frames(n_frames: int, fps) -> float:
    fps = float(fps)
    if not fps > 0 or not math.isfinite(fps):
        raise AngieInputError(f"frame rate {fps} is not positive; use e.g. 25")
    if int(n_frames) < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    return fps


def _nearest(times: np.ndarray, rate: float, n: int) -> np.ndarray:
    """Index of the frame (rate per second, n frames) nearest to each time, clipped."""
    idx = np.floor(np.asarray(times, np.float64) * rate + 0.5).astype(np.int64)
    return np.clip(idx, 0, max(n - 1, 0))


# ----------------------------------------------------------------------------- MFCC

def _as_wave(wave) -> np.ndarray:
    w = np.asarray(wave, dtype=np.float32).reshape(-1)
    if w.size == 0:
        w = np.zeros(1, np.float32)
    return np.nan_to_num(w, nan=0.0, posinf=0.0, neginf=0.0)


def _power_blocks(wave: np.ndarray, n_fft: int, hop: int, win_length: int):
    """Yield (start_frame, power spectrogram block (n_fft//2+1, frames)) of a centred,
    zero-padded STFT with a periodic Hann window (librosa.stft framing)."""
    import scipy.fft
    import scipy.signal
    pad = n_fft // 2
    w = wave.astype(np.float32, copy=False)
    n_frames = 1 + (len(w) + 2 * pad - n_fft) // hop
    win = scipy.signal.get_window("hann", win_length, fftbins=True).astype(np.float32)
    lp = (n_fft - win_length) // 2
    window = np.zeros(n_fft, np.float32)
    window[lp:lp + win_length] = win
    for a in range(0, n_frames, _BLOCK_FRAMES):
        # the block's samples of the zero-padded wave, without padding the whole wave (a
        # copy of an hour is 230 MB): zeros only where the block reaches past an end
        b = min(n_frames, a + _BLOCK_FRAMES)
        lo, hi = a * hop - pad, (b - 1) * hop - pad + n_fft
        seg = w[max(lo, 0):min(hi, len(w))]
        if lo < 0 or hi > len(w):
            seg = np.concatenate([np.zeros(max(0, -lo), np.float32), seg,
                                  np.zeros(max(0, hi - len(w)), np.float32)])
        blk = np.lib.stride_tricks.sliding_window_view(seg, n_fft)[::hop] * window
        spec = scipy.fft.rfft(blk, axis=1)                 # complex64 for float32
        yield a, (spec.real ** 2 + spec.imag ** 2).astype(np.float32).T


def _mfcc_params(cfg: AudioConfig):
    sr = cfg.sample_rate
    win = int(round(sr * cfg.mfcc_win_ms / 1000.0))
    hop = int(round(sr * cfg.mfcc_step_ms / 1000.0))
    return win, hop


def mfcc(wave: np.ndarray, cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """MFCC frames (1 + len // hop, n_cepstra - 1) float32; frame i centred at i * step.
    cfg.mfcc picks the variant: "librosa" (c1..c12 of a Hann-windowed dB mel spectrum)
    or "psf" (python_speech_features, see psf_mfcc)."""
    import librosa
    import scipy.fft
    w = _as_wave(wave)
    win, hop = _mfcc_params(cfg)
    if cfg.mfcc == "psf":
        # win // 2 zeros in front centre frame i at i * step as in the librosa variant;
        # the model reads n_cepstra - 1 columns: the log energy and c1..c11 (the paper's
        # "12 MFCCs" of 13 do not say which one it dropped; the energy is the loudness
        # that gestures follow, the last liftered cepstrum the least of it)
        return psf_mfcc(w, cfg, lead=win // 2, n_frames=1 + len(w) // hop)[:, :cfg.n_cepstra - 1]
    n_fft = max(cfg.n_fft, win)
    fb = librosa.filters.mel(sr=cfg.sample_rate, n_fft=n_fft, n_mels=cfg.n_filters
                             ).astype(np.float32)
    n_total = 1 + len(w) // hop
    out = np.empty((n_total, cfg.n_cepstra - 1), np.float32)
    for a, p in _power_blocks(w, n_fft, hop, win):
        mel_db = 10.0 * np.log10(np.maximum(fb @ p, _AMIN))
        c = scipy.fft.dct(mel_db, type=2, norm="ortho", axis=0)[1:cfg.n_cepstra]
        out[a:a + c.shape[1]] = c.T
    return out


def psf_mfcc(wave: np.ndarray, cfg: AudioConfig = AudioConfig(), lead: int = 0,
             n_frames: Optional[int] = None) -> np.ndarray:
    """python_speech_features 0.6 `mfcc(wave, sr, winlen, winstep, n_cepstra, n_filters,
    n_fft)` with its other defaults (pre-emphasis 0.97, rectangular window, power / NFFT,
    mel filters 0 Hz..sr/2 on floor((NFFT + 1) f / sr) bins, natural log, DCT-II ortho,
    lifter 22, first column the log frame energy), as float32 (frames, n_cepstra), in
    blocks of frames so that an hour needs no hour-long copies.  `lead` zeros go in front
    of the wave before the pre-emphasis; `n_frames` (default: psf's count) frames are
    cut, zeros past the end as psf's framesig pads them."""
    import scipy.fft
    sr = cfg.sample_rate
    w = np.asarray(wave, np.float64).reshape(-1)
    win = int(math.floor(sr * cfg.mfcc_win_ms / 1000.0 + 0.5))     # psf's round_half_up
    hop = int(math.floor(sr * cfg.mfcc_step_ms / 1000.0 + 0.5))
    nfft = max(cfg.n_fft, win)       # = n_fft for the supplement's numbers (psf truncates)
    n = lead + len(w)                # the length of the padded signal
    if n_frames is None:
        n_frames = 1 if n <= win else 1 + int(math.ceil((n - win) / hop))
    mel = 2595.0 * np.log10(1.0 + (sr / 2.0) / 700.0)
    bins = np.floor((nfft + 1) * (700.0 * (10.0 ** (np.linspace(0.0, mel, cfg.n_filters + 2)
                                                     / 2595.0) - 1.0)) / sr)
    fb = np.zeros((cfg.n_filters, nfft // 2 + 1))
    k = np.arange(nfft // 2 + 1)
    for j in range(cfg.n_filters):
        lo, mid, hi = bins[j], bins[j + 1], bins[j + 2]
        up = (k >= lo) & (k < mid)
        down = (k >= mid) & (k < hi)
        fb[j, up] = (k[up] - lo) / (mid - lo)
        fb[j, down] = (hi - k[down]) / (hi - mid)
    lift = 1.0 + (22 / 2.0) * np.sin(np.pi * np.arange(cfg.n_cepstra) / 22)
    eps = np.finfo(float).eps
    out = np.empty((n_frames, cfg.n_cepstra), np.float32)
    for a in range(0, n_frames, _BLOCK_FRAMES):
        b = min(n_frames, a + _BLOCK_FRAMES)
        s0, s1 = a * hop, (b - 1) * hop + win          # padded-signal samples of the block
        # the padded signal over [s0 - 1, s1): zeros outside [lead, n)
        seg = np.zeros(s1 - s0 + 1)
        i0, i1 = max(s0 - 1, lead), min(s1, n)
        if i1 > i0:
            seg[i0 - (s0 - 1):i1 - (s0 - 1)] = w[i0 - lead:i1 - lead]
        e = seg[1:] - 0.97 * seg[:-1]                  # pre-emphasis; e[0] = x[0]
        if s0 == 0:
            e[0] = seg[1]
        if s1 > n:                                     # framesig pads after the pre-emphasis
            e[max(n - s0, 0):] = 0.0
        frames = np.lib.stride_tricks.sliding_window_view(e, win)[::hop]
        spec = np.fft.rfft(frames, nfft, axis=1)
        pspec = (spec.real ** 2 + spec.imag ** 2) / nfft
        energy = pspec.sum(1)
        energy = np.where(energy == 0, eps, energy)
        feat = pspec @ fb.T
        feat = np.where(feat == 0, eps, feat)
        c = scipy.fft.dct(np.log(feat), type=2, axis=1, norm="ortho")[:, :cfg.n_cepstra] * lift
        c[:, 0] = np.log(energy)
        out[a:b] = c
    return out


def mfcc_windows(wave: np.ndarray, n_frames: int, fps=25, cfg: AudioConfig = AudioConfig(),
                 _mfcc: Optional[np.ndarray] = None) -> np.ndarray:
    """(n_frames, 28, 12) float32: per video frame, the MFCC frames centred on n / fps."""
    fps = _check_frames(n_frames, fps)
    m = mfcc(wave, cfg) if _mfcc is None else _mfcc
    _, hop = _mfcc_params(cfg)
    rate = cfg.sample_rate / float(hop)                  # 100 MFCC frames per second
    t = np.arange(int(n_frames), dtype=np.float64) / fps
    centre = np.floor(t * rate + 0.5).astype(np.int64)
    W = cfg.mfcc_window
    idx = centre[:, None] + (np.arange(W) - W // 2)[None, :]
    idx = np.clip(idx, 0, m.shape[0] - 1)
    return np.ascontiguousarray(m[idx], np.float32)


# ----------------------------------------------------------------------------- onset

def _onset_envelope(w: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    """librosa.onset.onset_strength(y, sr, hop_length, lag) computed in blocks
    (same numbers, bounded memory)."""
    import librosa
    sr, hop = cfg.sample_rate, cfg.onset_hop
    fb = librosa.filters.mel(sr=sr, n_fft=_ENV_N_FFT, n_mels=_ENV_N_MELS).astype(np.float32)
    n_total = 1 + len(w) // hop
    s_db = np.empty((_ENV_N_MELS, n_total), np.float32)
    peak = 0.0
    for a, p in _power_blocks(w, _ENV_N_FFT, hop, _ENV_N_FFT):
        mel = fb @ p
        peak = max(peak, float(mel.max(initial=0.0)))
        s_db[:, a:a + mel.shape[1]] = 10.0 * np.log10(np.maximum(mel, _AMIN))
    # power_to_db(ref=np.max, top_db=80): the reference and the floor are per clip
    s_db -= np.float32(10.0 * np.log10(max(peak, _AMIN)))
    np.maximum(s_db, s_db.max(initial=-np.inf) - _ENV_TOP_DB, out=s_db)
    env = librosa.onset.onset_strength(S=s_db, sr=sr, hop_length=hop, lag=cfg.onset_lag,
                                       n_fft=_ENV_N_FFT)
    return np.nan_to_num(np.asarray(env, np.float32), nan=0.0, posinf=0.0, neginf=0.0)


def _tempogram(env: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    """librosa.feature.tempogram(onset_envelope=env, win_length=cfg.tempogram_win)
    (centred, per-frame max-normalised), computed in column blocks: same numbers,
    bounded memory."""
    import librosa
    win = cfg.tempogram_win
    n = env.shape[0]
    half = win // 2
    padded = np.pad(env, (half, half), mode="linear_ramp", end_values=(0, 0))
    out = np.empty((win, n), np.float32)
    # columns are independent; a block's FFT temporaries are about 80 KB per column
    for a in range(0, n, _BLOCK_FRAMES):
        b = min(n, a + _BLOCK_FRAMES)
        out[:, a:b] = librosa.feature.tempogram(
            onset_envelope=padded[a:b - 1 + win], sr=cfg.sample_rate,
            hop_length=cfg.onset_hop, win_length=win, center=False)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def _local_tempo(env: np.ndarray, tg: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    """librosa.feature.tempo(tg=tg, aggregate=None) in column blocks: (L,) BPM."""
    import librosa
    n = tg.shape[1]
    out = np.empty(n, np.float64)
    for a in range(0, n, _BLOCK_FRAMES * 4):
        b = min(n, a + _BLOCK_FRAMES * 4)
        out[a:b] = np.asarray(librosa.feature.tempo(
            onset_envelope=env, sr=cfg.sample_rate, hop_length=cfg.onset_hop,
            tg=tg[:, a:b], aggregate=None, max_tempo=_TEMPO_MAX_BPM), np.float64).reshape(-1)
    return out


#: the constant-Q chromagram is computed on blocks of this many seconds with
#: _CHROMA_MARGIN_S of audio on each side (whole-file CQT temporaries grow by about 30 MB
#: per minute of audio); audio up to _CHROMA_BLOCK_S + 2 margins is one block, the exact
#: whole-file result
_CHROMA_BLOCK_S = 120.0
_CHROMA_MARGIN_S = 4.0


def _chroma(w: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    """librosa.feature.chroma_cqt(y=w, hop_length=hop, tuning=0), (n_chroma, frames),
    in blocks whose margins cover the longest constant-Q filter (about 1.6 s at the
    lowest bin) and the early downsampling's filters, so the kept frames agree with the
    whole-file computation within float error (tests/core/test_audio.py)."""
    import librosa
    sr, hop = cfg.sample_rate, cfg.onset_hop

    def cqt(y):
        c = librosa.feature.chroma_cqt(y=y, sr=sr, hop_length=hop, tuning=0.0, n_chroma=cfg.n_chroma)
        return np.nan_to_num(np.asarray(c, np.float32))
    block = int(_CHROMA_BLOCK_S * sr) // hop            # in frames; blocks start on a frame
    margin = int(math.ceil(_CHROMA_MARGIN_S * sr / hop))
    n = 1 + len(w) // hop
    if n <= block + 2 * margin:
        return cqt(w)
    out = np.empty((cfg.n_chroma, n), np.float32)
    for a in range(0, n, block):
        b = min(n, a + block)
        lo = max(0, a - margin)
        hi = min(len(w), (b + margin) * hop)
        c = cqt(w[lo * hop:hi])
        out[:, a:b] = _fit(c[:, a - lo:], b - a)
    return out


def _fit(a: np.ndarray, n: int) -> np.ndarray:
    """Trim or edge-pad the last axis of `a` to n."""
    if a.shape[-1] >= n:
        return a[..., :n]
    if a.shape[-1] == 0:
        return np.zeros(a.shape[:-1] + (n,), a.dtype)
    pad = [(0, 0)] * (a.ndim - 1) + [(0, n - a.shape[-1])]
    return np.pad(a, pad, mode="edge")


def _is_silent(w: np.ndarray) -> bool:
    return not bool(np.any(np.abs(w) > _SILENCE_PEAK))


def _tempo_bins(cfg: AudioConfig) -> np.ndarray:
    return np.geomspace(_TEMPO_MIN_BPM, _TEMPO_MAX_BPM, cfg.n_tempo_bins)


def _soft_one_hot(bpm: np.ndarray, valid: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    """(n,) BPM -> (n, n_tempo_bins) Gaussian soft one-hot in log2 BPM, rows sum to 1."""
    nb = cfg.n_tempo_bins
    centres = np.log2(_tempo_bins(cfg))
    sigma = (centres[-1] - centres[0]) / max(nb - 1, 1) if nb > 1 else 1.0
    b = np.clip(np.nan_to_num(np.asarray(bpm, np.float64), nan=_TEMPO_MIN_BPM,
                              posinf=_TEMPO_MAX_BPM, neginf=_TEMPO_MIN_BPM),
                _TEMPO_MIN_BPM, _TEMPO_MAX_BPM)
    g = np.exp(-0.5 * ((np.log2(b)[:, None] - centres[None, :]) / sigma) ** 2)
    s = g.sum(axis=1, keepdims=True)
    g = np.where(s > _EPS, g / np.maximum(s, _EPS), 0.0)
    g[~np.asarray(valid, bool)] = 0.0
    return g.astype(np.float32)


def onset_analysis(wave: np.ndarray, cfg: AudioConfig = AudioConfig()) -> dict:
    """Everything at the onset rate (sr / hop frames per second), each transform once.

    Returns a dict: ``envelope`` (L,) raw onset strength, ``strength`` (L,) normalised,
    ``chroma`` (n_chroma, L), ``tempogram`` (tempogram_win, L), ``tempo_bpm`` (L,)
    (0 where undefined), ``tempo_onehot`` (L, n_tempo_bins), ``beat_frames`` (B,) onset
    frame indices, ``beat_times`` (B,) and ``onset_times`` (O,) in seconds,
    ``rate`` (onset frames per second)."""
    import librosa
    w = _as_wave(wave)
    sr, hop = cfg.sample_rate, cfg.onset_hop
    L = 1 + len(w) // hop
    rate = sr / float(hop)
    empty = np.zeros(0, np.float64)
    if _is_silent(w):
        return dict(envelope=np.zeros(L, np.float32), strength=np.zeros(L, np.float32),
                    chroma=np.zeros((cfg.n_chroma, L), np.float32),
                    tempogram=np.zeros((cfg.tempogram_win, L), np.float32),
                    tempo_bpm=np.zeros(L, np.float32),
                    tempo_onehot=np.zeros((L, cfg.n_tempo_bins), np.float32),
                    beat_frames=np.zeros(0, np.int64), beat_times=empty,
                    onset_times=empty, rate=rate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = _fit(_onset_envelope(w, cfg), L)

        chroma = _fit(_chroma(w, cfg), L)

        if env.any():
            tg = _tempogram(env, cfg)
            # the beat tracker's tempo: librosa's global estimate, from the same
            # 384-frame tempogram instead of a second 8 s one
            bpm0 = float(np.asarray(librosa.feature.tempo(
                onset_envelope=env, sr=sr, hop_length=hop, tg=tg, aggregate=np.mean,
                max_tempo=_TEMPO_MAX_BPM)).reshape(-1)[0])
            if not (np.isfinite(bpm0) and bpm0 > 0):
                bpm0 = None
            _, beats = librosa.beat.beat_track(onset_envelope=env, sr=sr, hop_length=hop,
                                               bpm=bpm0, units="frames")
            # librosa's peak-picking defaults in frames, but at least one frame of
            # local-maximum context and wait (at 31.25 Hz its 30 ms round down to 0,
            # which reports one onset twice on neighbouring frames)
            onsets = librosa.onset.onset_detect(
                onset_envelope=env, sr=sr, hop_length=hop, units="time",
                pre_max=max(1, int(0.03 * rate)), post_max=1, pre_avg=int(0.10 * rate),
                post_avg=int(0.10 * rate) + 1, wait=max(1, int(0.03 * rate)), delta=0.07)
        else:
            tg = np.zeros((cfg.tempogram_win, L), np.float32)
            beats = np.zeros(0, np.int64)
            onsets = empty
        tg = _fit(tg, L)
        valid = tg.max(axis=0) > _EPS
        if valid.any():
            bpm = _local_tempo(env, tg, cfg)
        else:
            bpm = np.zeros(L)
    bpm = np.where(valid & np.isfinite(bpm), bpm, 0.0)

    scale = float(np.percentile(env, 99.0)) if env.size else 0.0
    if not scale > _EPS:
        scale = float(env.max(initial=0.0))
    strength = (np.clip(env / scale, 0.0, _ONSET_STRENGTH_CLIP) if scale > _EPS
                else np.zeros_like(env))

    beats = np.asarray(beats, np.int64).reshape(-1)
    beats = beats[(beats >= 0) & (beats < L)]
    return dict(envelope=env, strength=strength.astype(np.float32), chroma=chroma,
                tempogram=tg, tempo_bpm=bpm.astype(np.float32),
                tempo_onehot=_soft_one_hot(bpm, valid, cfg),
                beat_frames=beats, beat_times=beats * (hop / float(sr)),
                onset_times=np.asarray(onsets, np.float64).reshape(-1), rate=rate)


def _onset_columns(an: dict, n_frames: int, fps: float):
    """Per video frame: the nearest onset frame, the beat flag and the onset strength
    (vectors of n_frames)."""
    L = an["envelope"].shape[0]
    n = int(n_frames)
    idx = _nearest(np.arange(n, dtype=np.float64) / fps, an["rate"], L)
    beat = np.zeros(n, np.float32)
    bt = an["beat_times"]
    if bt.size:
        bt = bt[bt * fps < n]                # beats after the last covered frame are dropped
        beat[_nearest(bt, fps, n)] = 1.0
    # onset strength is impulsive: each video frame takes the maximum over the onset
    # frames nearest to it (and its own nearest onset frame), so that no peak is lost
    # when fps < the onset rate
    strength = an["strength"][idx].copy()
    owner = _nearest(np.arange(L, dtype=np.float64) / an["rate"], fps, n)
    keep = np.arange(L) / an["rate"] * fps < n - 0.5
    np.maximum.at(strength, owner[keep], an["strength"][keep])
    return idx, beat, strength


def _onset_rows(an: dict, idx, beat, strength, cfg: AudioConfig) -> np.ndarray:
    out = np.concatenate([
        an["chroma"].T[idx],
        an["tempogram"].T[idx],
        strength[:, None],
        beat[:, None],
        an["tempo_onehot"][idx],
    ], axis=1).astype(np.float32)
    assert out.shape[1] == cfg.onset_dim, (out.shape, cfg.onset_dim)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def _onset_matrix(an: dict, n_frames: int, fps: float, cfg: AudioConfig) -> np.ndarray:
    return _onset_rows(an, *_onset_columns(an, n_frames, fps), cfg)


#: video frames per block when the onset feature is pooled to codes block by block
_CODE_BLOCK_FRAMES = 8192


def onset_codes(wave: np.ndarray, n_frames: int, fps, cfg: AudioConfig, frames_per_code: int,
                _analysis: Optional[dict] = None) -> np.ndarray:
    """pool_to_codes(onset_features(wave, n_frames, fps, cfg), frames_per_code), the same
    numbers, without the whole (n_frames, onset_dim) matrix (153 MB for an hour): rows
    are built and pooled in blocks of whole codes."""
    fps = _check_frames(n_frames, fps)
    an = onset_analysis(wave, cfg) if _analysis is None else _analysis
    idx, beat, strength = _onset_columns(an, n_frames, fps)
    k = int(frames_per_code)
    step = max(k, _CODE_BLOCK_FRAMES // k * k)
    parts = [pool_to_codes(_onset_rows(an, idx[a:a + step], beat[a:a + step], strength[a:a + step], cfg), k)
             for a in range(0, int(n_frames), step)]
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def onset_features(wave: np.ndarray, n_frames: int, fps=25,
                   cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """(n_frames, cfg.onset_dim) float32 onset feature aligned to video frames."""
    fps = _check_frames(n_frames, fps)
    return _onset_matrix(onset_analysis(wave, cfg), n_frames, fps, cfg)


def detect_beats(wave: np.ndarray, cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """Beat times in seconds (librosa.beat.beat_track on the onset envelope)."""
    return onset_analysis(wave, cfg)["beat_times"]


def onset_times(wave: np.ndarray, cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """Onset times in seconds (librosa.onset.onset_detect on the onset envelope)."""
    return onset_analysis(wave, cfg)["onset_times"]


# ----------------------------------------------------------------------------- codes

def pool_to_codes(features: np.ndarray, frames_per_code: int = 8) -> np.ndarray:
    """Mean over consecutive groups of `frames_per_code` frames along axis 0:
    (n, ...) -> (ceil(n / frames_per_code), ...); the last group is edge-padded."""
    f = np.asarray(features)
    k = int(frames_per_code)
    if k < 1:
        raise ValueError("frames_per_code must be >= 1")
    n = f.shape[0]
    if n == 0:
        return np.zeros((0,) + f.shape[1:], np.float32)
    g = -(-n // k)
    if g * k != n:
        f = np.concatenate([f, np.repeat(f[-1:], g * k - n, axis=0)], axis=0)
    return f.reshape((g, k) + f.shape[1:]).mean(axis=1, dtype=np.float64).astype(np.float32)


@dataclass
class AudioFeatures:
    """Both features of one clip, aligned to its video frames."""
    mfcc: np.ndarray        # (n_frames, 28, 12) float32
    onset: np.ndarray       # (n_frames, onset_dim) float32
    fps: float = 25.0

    @property
    def n_frames(self) -> int:
        return int(self.onset.shape[0])


def extract(wave: np.ndarray, n_frames: Optional[int] = None, fps=25,
            cfg: AudioConfig = AudioConfig()) -> AudioFeatures:
    """MFCC windows and onset feature for `n_frames` video frames (default: the
    frames that cover the wave)."""
    if n_frames is None:
        n_frames = n_video_frames(audio_duration(wave, cfg.sample_rate), fps)
    fps = _check_frames(n_frames, fps)
    return AudioFeatures(mfcc=mfcc_windows(wave, n_frames, fps, cfg),
                         onset=onset_features(wave, n_frames, fps, cfg), fps=fps)


def features_for(wave: np.ndarray, n_native: int, cfg):
    """MFCC windows (n_native, 28, 12) and per-frame onset features (n_native, D) of the
    first n_native frames at the native rate, the wave zero-padded to cover them (the
    same at inference and in data preparation)."""
    feats = extract(pad_to_cover(wave, n_native, cfg), n_native, NATIVE_FPS, cfg.audio)
    return feats.mfcc, feats.onset


def pad_to_cover(wave: np.ndarray, n_native: int, cfg) -> np.ndarray:
    """The wave zero-padded to cover n_native frames at the native rate (itself when it
    does); a caller that rebinds its name to the result frees the unpadded copy."""
    need = int(math.ceil(n_native / NATIVE_FPS * cfg.audio.sample_rate)) + cfg.audio.onset_hop
    if wave.shape[0] < need:
        wave = np.concatenate([wave, np.zeros(need - wave.shape[0], np.float32)])
    return wave


def motion_inputs(wave: np.ndarray, n_native: int, cfg):
    """What the motion predictor reads: MFCC windows (n_native, 28, 12) and the onset
    features pooled to the code rate (n_codes, D)."""
    wave = pad_to_cover(wave, n_native, cfg)
    mfcc = mfcc_windows(wave, n_native, NATIVE_FPS, cfg.audio)
    return mfcc, onset_codes(wave, n_native, NATIVE_FPS, cfg.audio, cfg.vq.downsample)
