"""Audio loading and the two audio features of ANGIE (supplement G).

Details: docs/ARCHITECTURE.md, "core/audio.py".
"""
from __future__ import annotations

import contextlib
import math
import os
import tempfile
import threading
import warnings
from dataclasses import dataclass
from typing import Optional

import numpy as np

from .config import AudioConfig
from .errors import AngieInputError, one_line
from .framerate import NATIVE_FPS

__all__ = [
    "ArrayWave", "AudioFeatures", "AudioReader", "MfccWindows", "WaveSource", "audio_duration",
    "detect_beats", "extract", "load_audio", "mfcc", "mfcc_windows", "n_video_frames",
    "psf_mfcc",
    "onset_analysis", "onset_features", "onset_times", "open_audio", "pool_to_codes",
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


def _mono(data: np.ndarray) -> np.ndarray:
    """libsndfile's (n, ch) float32 samples -> mono (n,) (the channels' mean)."""
    with np.errstate(invalid="ignore", over="ignore"):      # inf - inf: NaN, zeroed by _clean
        return data.mean(axis=1, dtype=np.float64).astype(np.float32) if data.shape[1] > 1 \
            else data[:, 0]


def _clean(wave: np.ndarray) -> np.ndarray:
    """Non-finite samples -> 0 and float samples clipped at +-_MAX_AMPLITUDE, in place
    where the array is ours (a second copy of an hour is 230 MB).  Sample by sample, so
    a block cleaned alone equals its part of the cleaned whole."""
    wave = np.nan_to_num(np.ascontiguousarray(wave, np.float32), nan=0.0, posinf=0.0,
                         neginf=0.0, copy=False)
    # float files may hold any finite value; 1e38 would overflow the resampler to inf/NaN
    np.clip(wave, -_MAX_AMPLITUDE, _MAX_AMPLITUDE, out=wave)
    return wave


def _av_blocks(path: str, max_seconds: Optional[float] = None, too_long=None):
    """Yield (mono samples (n,) float32, rate) blocks through PyAV/FFmpeg; raises
    AngieInputError.

    Frames are converted to packed float ("flt", one plane): PyAV's planar frames of
    more than 8 channels expose a plane too many and `to_ndarray` reads out of bounds
    (a segfault).  Decoding stops with `too_long(seconds)` as soon as more than
    `max_seconds` have been decoded, so a file whose header hides its length is never
    decoded whole.  A damaged tail ends the stream after what came before."""
    try:
        import av
    except ImportError:  # pragma: no cover - av is a dependency
        raise _bad(path, "cannot be read (not WAV/FLAC/OGG/MP3 and PyAV is not installed)",
                   "convert it to WAV or install the add-on's dependencies") from None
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

        def convert(f):
            nonlocal n_done
            ch = max(1, len(f.layout.channels))
            a = np.asarray(f.to_ndarray(), np.float32).reshape(-1)
            a = a[:(a.size // ch) * ch].reshape(-1, ch)
            n_done += a.shape[0]
            if max_seconds is not None and f.sample_rate and n_done / f.sample_rate > max_seconds:
                raise too_long(n_done / f.sample_rate)
            return a.mean(axis=1, dtype=np.float32) if ch > 1 else a[:, 0].copy()

        def frames():
            for frame in container.decode(stream):
                yield from resampler.resample(frame)
            yield from resampler.resample(None)

        rate = None
        try:
            for f in frames():
                rate = rate or f.sample_rate
                yield convert(f), int(rate)
        except AngieInputError:
            raise
        except Exception:
            if not n_done:      # nothing decodable; a damaged tail keeps what came before
                raise _bad(path, "is corrupt or truncated and could not be decoded",
                           _FIX_FORMAT) from None
    finally:
        container.close()


def _decode_av(path: str, max_seconds: Optional[float] = None, too_long=None):
    """(mono samples (n,) float32, rate) of the whole file through PyAV (_av_blocks)."""
    chunks, rate = [], 0
    for a, r in _av_blocks(path, max_seconds, too_long):
        chunks.append(a)
        rate = r
    if not chunks:
        return np.zeros(0, np.float32), int(rate)
    return np.concatenate(chunks).astype(np.float32, copy=False), int(rate)


def _check_file(path) -> str:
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
    return path


def _too_long(path: str, max_seconds):
    def too_long(seconds: float) -> AngieInputError:
        return _bad(path, f"is {seconds:.1f} s long, more than the limit of "
                          f"{float(max_seconds):.1f} s",
                    "trim the audio or raise the length limit")
    return too_long


def _check_header(path: str, max_seconds, too_long) -> Optional[float]:
    d = _header_duration(path)
    if max_seconds is not None and d is not None and d > max_seconds:
        raise too_long(d)
    return d


def load_audio(path, sr: int = 16000, max_seconds: Optional[float] = None) -> np.ndarray:
    """Decode `path` to a float32 mono wave at `sr` Hz, shape (n,).

    Stereo and multichannel audio is averaged over channels; any sample rate is
    resampled with soxr.  `max_seconds` rejects longer files (checked from the header
    before decoding when the header tells the length, else after decoding).
    `open_audio` is the same decoding read block by block."""
    path = _check_file(path)
    too_long = _too_long(path, max_seconds)
    _check_header(path, max_seconds, too_long)

    got = _decode_soundfile(path)
    if got is not None:
        data, rate = got
        wave = _mono(data)
    else:
        wave, rate = _decode_av(path, max_seconds, too_long)

    if wave.size == 0:
        raise _bad(path, "contains no samples", "choose an audio file that contains sound")
    if rate <= 0:
        raise _bad(path, "has an invalid sample rate", _FIX_FORMAT)
    if max_seconds is not None and wave.size / rate > max_seconds:
        raise too_long(wave.size / rate)
    wave = _clean(wave)
    if rate != sr:
        import librosa
        wave = librosa.resample(wave, orig_sr=rate, target_sr=sr, res_type="soxr_hq")
        wave = np.ascontiguousarray(wave, np.float32)
        if wave.size == 0:
            raise _bad(path, "contains no samples", "choose an audio file that contains sound")
    return wave


# ----------------------------------------------------------------------------- wave sources

class WaveSource:
    """A mono float32 wave read by segments: `n` samples, of which the first `n_real`
    were decoded and the rest are zeros (the padding of `pad_to_cover`, free)."""
    n: int
    n_real: int

    def _read(self, lo: int, hi: int) -> np.ndarray:      # 0 <= lo < hi <= n_real
        raise NotImplementedError

    def samples(self, lo: int, hi: int) -> np.ndarray:
        """Samples lo..hi-1 (hi - lo of them), zeros outside 0..n_real-1."""
        a, b = max(lo, 0), min(hi, self.n_real)
        seg = self._read(a, b) if b > a else np.zeros(0, np.float32)
        if lo < 0 or hi > self.n_real:
            left = min(max(0, -lo), hi - lo)
            seg = np.concatenate([np.zeros(left, np.float32), seg,
                                  np.zeros(hi - lo - left - seg.shape[0], np.float32)])
        return seg

    def padded(self, n: int) -> "WaveSource":
        """The same wave seen as at least n samples long (zeros after its end)."""
        import copy
        other = copy.copy(self)
        other.n = max(self.n, int(n))
        return other

    def blocks(self, size: int = 1 << 20):
        """Yield consecutive segments of at most `size` samples covering 0..n-1."""
        for a in range(0, self.n, size):
            yield self.samples(a, min(self.n, a + size))


class ArrayWave(WaveSource):
    """A wave in memory as a WaveSource."""

    def __init__(self, wave: np.ndarray):
        self.wave = wave
        self.n = self.n_real = int(wave.shape[0])

    def _read(self, lo, hi):
        return self.wave[lo:hi]


#: audio up to this long (from the header) is decoded whole by `open_audio` (5 MB at
#: 16 kHz); longer audio is read block by block
WHOLE_DECODE_S = 128.0
#: samples per block of the streamed decoding
_DECODE_BLOCK = 1 << 18
#: file formats in which libsndfile seeks to the exact sample (read in place at the
#: model's rate; other formats and other rates are decoded once into a temporary file)
_SEEKABLE = ("WAV", "WAVEX", "AIFF", "AIFC", "W64", "RF64", "FLAC", "CAF", "AU")


class AudioReader(WaveSource):
    """A decoded audio file read block by block: the samples `load_audio` returns, without
    holding them.  A WAV/FLAC at the model's rate is read in place; anything else is
    decoded, averaged to mono, cleaned and resampled (soxr's stream, which gives the same
    samples as its one-shot resampling) once, block by block, into an anonymous
    temporary file (4 bytes per sample: 230 MB per hour at 16 kHz).  Close it (or use it
    as a context manager) to release the file."""

    def __init__(self, path: str, sr: int, max_seconds: Optional[float], too_long):
        self.path, self.sr = path, int(sr)
        self._sf = self._tmp = None
        try:
            import soundfile as sf
            f = sf.SoundFile(path)
        except Exception:
            f = None
        if f is not None and f.samplerate == self.sr and f.format in _SEEKABLE and f.seekable() \
                and f.frames > 0:
            self._sf, self.channels = f, f.channels
            self.n = self.n_real = int(f.frames)
            if max_seconds is not None and self.n / self.sr > max_seconds:
                raise too_long(self.n / self.sr)
            return
        if f is not None:
            try:
                self._spill(self._sf_blocks(f), max_seconds, too_long)
                return
            except AngieInputError:
                raise
            except Exception:       # libsndfile failed part-way: decode it with FFmpeg instead
                pass
            finally:
                f.close()
        self._spill(_av_blocks(path, max_seconds, too_long), max_seconds, too_long)

    @staticmethod
    def _sf_blocks(f):
        rate = int(f.samplerate)
        while True:
            data = f.read(_DECODE_BLOCK, dtype="float32", always_2d=True)
            if data.shape[0] == 0:
                return
            yield _mono(data), rate

    def _spill(self, blocks, max_seconds, too_long) -> None:
        import tempfile
        if self._tmp is not None:
            self._tmp.close()
        self._tmp = tempfile.TemporaryFile(prefix="angie-audio-")
        n_in, rate, stream = 0, 0, None
        n_out = 0
        for a, rate in blocks:
            if rate <= 0:
                raise _bad(self.path, "has an invalid sample rate", _FIX_FORMAT)
            n_in += a.shape[0]
            if max_seconds is not None and n_in / rate > max_seconds:
                raise too_long(n_in / rate)
            a = _clean(a)
            if rate != self.sr:
                if stream is None:
                    import soxr
                    stream = soxr.ResampleStream(rate, self.sr, 1, dtype="float32", quality="HQ")
                a = stream.resample_chunk(a)
            self._tmp.write(np.ascontiguousarray(a, np.float32).tobytes())
            n_out += a.shape[0]
        if n_in == 0:
            raise _bad(self.path, "contains no samples", "choose an audio file that contains sound")
        if stream is not None:
            tail = stream.resample_chunk(np.zeros(0, np.float32), last=True)
            self._tmp.write(np.ascontiguousarray(tail, np.float32).tobytes())
            n_out += tail.shape[0]
            # librosa.resample(fix=True): exactly ceil(n * ratio) samples
            want = int(np.ceil(n_in * (float(self.sr) / rate)))
            self.n, self.n_real = want, min(n_out, want)
        else:
            self.n = self.n_real = n_out
        if self.n == 0:
            raise _bad(self.path, "contains no samples", "choose an audio file that contains sound")
        self._tmp.flush()

    def _read(self, lo, hi):
        if self._sf is not None:
            self._sf.seek(lo)
            return _clean(_mono(self._sf.read(hi - lo, dtype="float32", always_2d=True)))
        self._tmp.seek(lo * 4)
        return np.fromfile(self._tmp, np.float32, hi - lo)

    def close(self) -> None:
        for f in (self._sf, self._tmp):
            if f is not None:
                f.close()
        self._sf = self._tmp = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_audio(path, sr: int = 16000, max_seconds: Optional[float] = None,
               whole_seconds: float = WHOLE_DECODE_S) -> WaveSource:
    """The wave of `load_audio(path, sr, max_seconds)` as a WaveSource, with the same
    checks and refusals: an ArrayWave when the header says at most `whole_seconds`,
    else an AudioReader (whose memory does not grow with the length).  The samples are
    the same either way (tests/core/test_audio.py)."""
    path = _check_file(path)
    too_long = _too_long(path, max_seconds)
    d = _check_header(path, max_seconds, too_long)
    if d is not None and d <= whole_seconds:
        return ArrayWave(load_audio(path, sr, max_seconds))
    return AudioReader(path, sr, max_seconds, too_long)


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


_LIBROSA = None
_LIBROSA_GUARD = threading.Lock()


def jit_ready():
    """librosa, with the numba kernels the features use compiled or loaded in this process.

    librosa compiles its kernels on first use and caches the machine code on disk
    (`cache=True`); two processes compiling at once leave a cache that makes every later
    process crash with SIGSEGV (measured: three fresh processes, numba 0.61 and 0.68).  So
    the first use in a process runs every kernel on a short wave while it holds an
    exclusive lock beside the cache: one process compiles and writes, the others wait,
    then load.  Afterwards the kernels are in memory and the disk cache is not touched."""
    global _LIBROSA
    if _LIBROSA is not None:
        return _LIBROSA
    with _LIBROSA_GUARD:
        if _LIBROSA is None:
            import librosa
            with _cache_lock(librosa):
                _LIBROSA = librosa              # first: the warm-up below calls back in
                try:
                    _warm_up()
                except BaseException:
                    _LIBROSA = None
                    raise
    return _LIBROSA


def _warm_up() -> None:
    rng = np.random.default_rng(0)
    sr = AudioConfig().sample_rate
    t = np.arange(4 * sr) / sr
    w = 0.05 * rng.standard_normal(t.size) * (np.sin(2 * np.pi * 2.0 * t) > 0)   # 2 Hz bursts
    w = (w + 0.2 * np.sin(2 * np.pi * 220.0 * t) * (np.sin(2 * np.pi * 1.0 * t) > 0)).astype(np.float32)
    onset_analysis(w)
    mfcc(w)


@contextlib.contextmanager
def _cache_lock(librosa):
    """An exclusive lock on a file beside numba's cache (NUMBA_CACHE_DIR, else librosa's own
    folder where its caches go, else the temporary folder); none where none can be made."""
    where = os.environ.get("NUMBA_CACHE_DIR") or os.path.dirname(librosa.__file__)
    if not os.access(where, os.W_OK):
        where = tempfile.gettempdir()
    try:
        fd = os.open(os.path.join(where, f".angie-jit-{os.getuid() if hasattr(os, 'getuid') else 0}.lock"),
                     os.O_RDWR | os.O_CREAT, 0o600)
    except OSError:
        yield
        return
    try:
        if os.name == "nt":
            import msvcrt
            while True:
                try:
                    msvcrt.locking(fd, msvcrt.LK_LOCK, 1)   # retries for 10 s, then raises
                    break
                except OSError:
                    continue
        else:
            import fcntl
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        if os.name == "nt":
            try:
                msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)
            except OSError:
                pass
        os.close(fd)                                  # on POSIX closing releases the lock


def _source(wave) -> WaveSource:
    """A WaveSource as it is; an array, cleaned, as an ArrayWave."""
    return wave if isinstance(wave, WaveSource) else ArrayWave(_as_wave(wave))


def _power_blocks(src: WaveSource, n_fft: int, hop: int, win_length: int):
    """Yield (start_frame, power spectrogram block (n_fft//2+1, frames)) of a centred,
    zero-padded STFT with a periodic Hann window (librosa.stft framing)."""
    import scipy.fft
    import scipy.signal
    pad = n_fft // 2
    n_frames = 1 + (src.n + 2 * pad - n_fft) // hop
    win = scipy.signal.get_window("hann", win_length, fftbins=True).astype(np.float32)
    lp = (n_fft - win_length) // 2
    window = np.zeros(n_fft, np.float32)
    window[lp:lp + win_length] = win
    for a in range(0, n_frames, _BLOCK_FRAMES):
        # the block's samples of the zero-padded wave, read from the source (never the
        # whole wave, nor a padded copy of it)
        b = min(n_frames, a + _BLOCK_FRAMES)
        seg = src.samples(a * hop - pad, (b - 1) * hop - pad + n_fft)
        blk = np.lib.stride_tricks.sliding_window_view(seg, n_fft)[::hop] * window
        spec = scipy.fft.rfft(blk, axis=1)                 # complex64 for float32
        yield a, (spec.real ** 2 + spec.imag ** 2).astype(np.float32).T


def _mfcc_params(cfg: AudioConfig):
    sr = cfg.sample_rate
    win = int(round(sr * cfg.mfcc_win_ms / 1000.0))
    hop = int(round(sr * cfg.mfcc_step_ms / 1000.0))
    return win, hop


def mfcc(wave, cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """MFCC frames (1 + len // hop, n_cepstra - 1) float32; frame i centred at i * step.
    `wave`: an array or a WaveSource.  cfg.mfcc picks the variant: "librosa" (c1..c12 of
    a Hann-windowed dB mel spectrum) or "psf" (python_speech_features, see psf_mfcc)."""
    librosa = jit_ready()
    import scipy.fft
    src = _source(wave)
    win, hop = _mfcc_params(cfg)
    if cfg.mfcc == "psf":
        # win // 2 zeros in front centre frame i at i * step as in the librosa variant;
        # the model reads n_cepstra - 1 columns: the log energy and c1..c11 (the paper's
        # "12 MFCCs" of 13 do not say which one it dropped; the energy is the loudness
        # that gestures follow, the last liftered cepstrum the least of it)
        return psf_mfcc(src, cfg, lead=win // 2, n_frames=1 + src.n // hop)[:, :cfg.n_cepstra - 1]
    n_fft = max(cfg.n_fft, win)
    fb = librosa.filters.mel(sr=cfg.sample_rate, n_fft=n_fft, n_mels=cfg.n_filters
                             ).astype(np.float32)
    n_total = 1 + src.n // hop
    out = np.empty((n_total, cfg.n_cepstra - 1), np.float32)
    for a, p in _power_blocks(src, n_fft, hop, win):
        mel_db = 10.0 * np.log10(np.maximum(fb @ p, _AMIN))
        c = scipy.fft.dct(mel_db, type=2, norm="ortho", axis=0)[1:cfg.n_cepstra]
        out[a:a + c.shape[1]] = c.T
    return out


def psf_mfcc(wave, cfg: AudioConfig = AudioConfig(), lead: int = 0,
             n_frames: Optional[int] = None) -> np.ndarray:
    """python_speech_features 0.6 `mfcc(wave, sr, winlen, winstep, n_cepstra, n_filters,
    n_fft)` with its other defaults (pre-emphasis 0.97, rectangular window, power / NFFT,
    mel filters 0 Hz..sr/2 on floor((NFFT + 1) f / sr) bins, natural log, DCT-II ortho,
    lifter 22, first column the log frame energy), as float32 (frames, n_cepstra), in
    blocks of frames so that an hour needs no hour-long copies.  `lead` zeros go in front
    of the wave before the pre-emphasis; `n_frames` (default: psf's count) frames are
    cut, zeros past the end as psf's framesig pads them.  `wave`: an array or a WaveSource."""
    import scipy.fft
    sr = cfg.sample_rate
    src = _source(wave)
    win = int(math.floor(sr * cfg.mfcc_win_ms / 1000.0 + 0.5))     # psf's round_half_up
    hop = int(math.floor(sr * cfg.mfcc_step_ms / 1000.0 + 0.5))
    nfft = max(cfg.n_fft, win)       # = n_fft for the supplement's numbers (psf truncates)
    n = lead + src.n                 # the length of the padded signal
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
            seg[i0 - (s0 - 1):i1 - (s0 - 1)] = src.samples(i0 - lead, i1 - lead)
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


class MfccWindows:
    """The MFCC windows (n_frames, 28, 12) of video frames at `fps`, built on demand from
    the MFCC frames (12 floats per 10 ms: 17 MB per hour instead of 121 MB of windows at
    25 fps).  `rows(a, b)` are frames a..b-1 of `mfcc_windows`, the same numbers;
    np.asarray gives them all."""

    def __init__(self, frames: np.ndarray, n_frames: int, fps, cfg: AudioConfig = AudioConfig()):
        self.fps = _check_frames(n_frames, fps)
        self.frames, self.n_frames, self.cfg = frames, int(n_frames), cfg
        self.shape = (self.n_frames, cfg.mfcc_window, frames.shape[1])

    def __len__(self) -> int:
        return self.n_frames

    def rows(self, a: int, b: int) -> np.ndarray:
        m = self.frames
        _, hop = _mfcc_params(self.cfg)
        rate = self.cfg.sample_rate / float(hop)          # 100 MFCC frames per second
        t = np.arange(int(a), int(b), dtype=np.float64) / self.fps
        centre = np.floor(t * rate + 0.5).astype(np.int64)
        W = self.cfg.mfcc_window
        idx = centre[:, None] + (np.arange(W) - W // 2)[None, :]
        idx = np.clip(idx, 0, m.shape[0] - 1)
        return np.ascontiguousarray(m[idx], np.float32)

    def __array__(self, dtype=None, copy=None):
        out = self.rows(0, self.n_frames)
        return out if dtype is None else out.astype(dtype)


def mfcc_windows(wave, n_frames: int, fps=25, cfg: AudioConfig = AudioConfig(),
                 _mfcc: Optional[np.ndarray] = None) -> np.ndarray:
    """(n_frames, 28, 12) float32: per video frame, the MFCC frames centred on n / fps."""
    fps = _check_frames(n_frames, fps)
    m = mfcc(wave, cfg) if _mfcc is None else _mfcc
    return MfccWindows(m, n_frames, fps, cfg).rows(0, n_frames)


# ----------------------------------------------------------------------------- onset

#: onset frames (at 31.25 per second) of dB spectrogram kept between the two passes of
#: _onset_envelope (2 MB per 4096 frames); longer audio computes the spectrogram twice
_ENV_CACHE_FRAMES = 1 << 14


def _onset_envelope(src: WaveSource, cfg: AudioConfig) -> np.ndarray:
    """librosa.onset.onset_strength(y, sr, hop_length, lag), the same numbers, in blocks.

    The dB reference (the clip's peak) and the 80 dB floor are per clip: a first pass
    over the spectrogram finds both, the second turns each block into its envelope
    frames (librosa's own onset_strength, fed the last frames of the previous block so
    that its lag and centring padding see what the whole spectrogram would show)."""
    librosa = jit_ready()
    sr, hop = cfg.sample_rate, cfg.onset_hop
    fb = librosa.filters.mel(sr=sr, n_fft=_ENV_N_FFT, n_mels=_ENV_N_MELS).astype(np.float32)
    n_total = 1 + src.n // hop

    def db_blocks():
        for _, p in _power_blocks(src, _ENV_N_FFT, hop, _ENV_N_FFT):
            mel = fb @ p
            yield mel, 10.0 * np.log10(np.maximum(mel, _AMIN))

    keep = n_total <= _ENV_CACHE_FRAMES
    cache = []
    peak = 0.0
    db_max = np.full(1, -np.inf, np.float32)
    for mel, db in db_blocks():
        peak = max(peak, float(mel.max(initial=0.0)))
        db_max = np.maximum(db_max, db.max(initial=-np.inf))
        if keep:
            cache.append(db)
    # power_to_db(ref=np.max, top_db=80): the reference and the floor are per clip; the
    # floor is max(s_db) - 80 with max(s_db) = max(db) - ref (rounding is monotonic)
    ref = np.float32(10.0 * np.log10(max(peak, _AMIN)))
    floor = (db_max - ref).max(initial=-np.inf) - _ENV_TOP_DB
    pw = cfg.onset_lag + _ENV_N_FFT // (2 * hop)       # frames onset_strength looks back
    env = np.empty(n_total, np.float32)
    carry, pos = None, 0
    for db in (cache if keep else (db for _, db in db_blocks())):
        s_db = db - ref
        np.maximum(s_db, floor, out=s_db)
        S = s_db if carry is None else np.concatenate([carry, s_db], axis=1)
        e = librosa.onset.onset_strength(S=S, sr=sr, hop_length=hop, lag=cfg.onset_lag,
                                         n_fft=_ENV_N_FFT)
        k = 0 if carry is None else carry.shape[1]
        env[pos:pos + s_db.shape[1]] = e[k:]
        pos += s_db.shape[1]
        carry = S[:, -pw:]
    del cache
    return np.nan_to_num(env[:pos], nan=0.0, posinf=0.0, neginf=0.0)


def _padded_envelope(env: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    half = cfg.tempogram_win // 2
    return np.pad(env, (half, half), mode="linear_ramp", end_values=(0, 0))


def _tempogram_block(padded: np.ndarray, n: int, j: int, cfg: AudioConfig) -> np.ndarray:
    """Columns j*B .. (j+1)*B-1 (B = _BLOCK_FRAMES, at most n) of
    librosa.feature.tempogram(onset_envelope=env, win_length=cfg.tempogram_win)
    (centred, per-frame max-normalised); `padded` = _padded_envelope(env)."""
    librosa = jit_ready()
    win = cfg.tempogram_win
    a, b = j * _BLOCK_FRAMES, min(n, (j + 1) * _BLOCK_FRAMES)
    # columns are independent; a block's FFT temporaries are about 80 KB per column
    tg = librosa.feature.tempogram(
        onset_envelope=padded[a:b - 1 + win], sr=cfg.sample_rate,
        hop_length=cfg.onset_hop, win_length=win, center=False)
    return np.nan_to_num(tg, nan=0.0, posinf=0.0, neginf=0.0)


def _tempogram(env: np.ndarray, cfg: AudioConfig) -> np.ndarray:
    """The whole tempogram (tempogram_win, L), from its blocks."""
    n = env.shape[0]
    padded = _padded_envelope(env, cfg)
    out = np.empty((cfg.tempogram_win, n), np.float32)
    for j in range(-(-n // _BLOCK_FRAMES)):
        out[:, j * _BLOCK_FRAMES:(j + 1) * _BLOCK_FRAMES] = _tempogram_block(padded, n, j, cfg)
    return out


#: onset frames up to which the tempogram's mean (the beat tracker's global tempo) is
#: taken over the whole tempogram, librosa's exact numbers (12.6 MB at most); longer
#: audio sums it block by block in float64 (within 1e-6 of it)
_TEMPO_WHOLE_FRAMES = 1 << 13


def _tempo_pass(env: np.ndarray, cfg: AudioConfig):
    """One pass over the tempogram's blocks without keeping them: (bpm0, the global
    tempo of librosa.feature.tempo(tg=tg, aggregate=np.mean) or None; valid (L,), the
    columns with a defined tempogram; bpm (L,) float64 = librosa.feature.tempo(tg=tg,
    aggregate=None), 0 where not valid)."""
    librosa = jit_ready()
    sr, hop = cfg.sample_rate, cfg.onset_hop
    n = env.shape[0]
    padded = _padded_envelope(env, cfg)
    valid = np.zeros(n, bool)
    bpm = np.zeros(n, np.float64)
    whole = n <= _TEMPO_WHOLE_FRAMES
    kept, total = [], np.zeros((cfg.tempogram_win, 1), np.float64)
    for j in range(-(-n // _BLOCK_FRAMES)):
        a = j * _BLOCK_FRAMES
        tg = _tempogram_block(padded, n, j, cfg)
        b = a + tg.shape[1]
        valid[a:b] = tg.max(axis=0) > _EPS
        bpm[a:b] = np.asarray(librosa.feature.tempo(
            onset_envelope=env, sr=sr, hop_length=hop, tg=tg, aggregate=None,
            max_tempo=_TEMPO_MAX_BPM), np.float64).reshape(-1)
        if whole:
            kept.append(tg)
        else:
            total += tg.sum(axis=1, keepdims=True, dtype=np.float64)
    # the beat tracker's tempo: librosa's global estimate, from the same 384-frame
    # tempogram instead of a second 8 s one
    if whole:
        tg, agg = (kept[0] if len(kept) == 1 else np.concatenate(kept, axis=1)), np.mean
    else:
        tg, agg = (total / n).astype(np.float32), None
    bpm0 = float(np.asarray(librosa.feature.tempo(
        onset_envelope=env, sr=sr, hop_length=hop, tg=tg, aggregate=agg,
        max_tempo=_TEMPO_MAX_BPM)).reshape(-1)[0])
    bpm = np.where(valid & np.isfinite(bpm), bpm, 0.0)
    return (bpm0 if np.isfinite(bpm0) and bpm0 > 0 else None), valid, bpm


#: the constant-Q chromagram is computed on blocks of this many seconds with
#: _CHROMA_MARGIN_S of audio on each side (whole-file CQT temporaries grow by about 30 MB
#: per minute of audio); audio up to _CHROMA_BLOCK_S + 2 margins is one block, the exact
#: whole-file result
_CHROMA_BLOCK_S = 120.0
_CHROMA_MARGIN_S = 4.0


def _chroma(w, cfg: AudioConfig) -> np.ndarray:
    """librosa.feature.chroma_cqt(y=w, hop_length=hop, tuning=0), (n_chroma, frames),
    in blocks whose margins cover the longest constant-Q filter (about 1.6 s at the
    lowest bin) and the early downsampling's filters, so the kept frames agree with the
    whole-file computation within float error (tests/core/test_audio.py).  `w`: an
    array or a WaveSource."""
    librosa = jit_ready()
    sr, hop = cfg.sample_rate, cfg.onset_hop
    src = _source(w)

    def cqt(y):
        c = librosa.feature.chroma_cqt(y=y, sr=sr, hop_length=hop, tuning=0.0, n_chroma=cfg.n_chroma)
        return np.nan_to_num(np.asarray(c, np.float32))
    block = int(_CHROMA_BLOCK_S * sr) // hop            # in frames; blocks start on a frame
    margin = int(math.ceil(_CHROMA_MARGIN_S * sr / hop))
    n = 1 + src.n // hop
    if n <= block + 2 * margin:
        return cqt(src.samples(0, src.n))
    out = np.empty((cfg.n_chroma, n), np.float32)
    for a in range(0, n, block):
        b = min(n, a + block)
        lo = max(0, a - margin)
        hi = min(src.n, (b + margin) * hop)
        c = cqt(src.samples(lo * hop, hi))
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


def _is_silent(src: WaveSource) -> bool:
    return not any(bool(np.any(np.abs(b) > _SILENCE_PEAK)) for b in src.blocks())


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


def onset_analysis(wave, cfg: AudioConfig = AudioConfig(), whole: bool = True) -> dict:
    """Everything at the onset rate (sr / hop frames per second), each transform once.
    `wave`: an array or a WaveSource.

    Returns a dict: ``envelope`` (L,) raw onset strength, ``strength`` (L,) normalised,
    ``chroma`` (n_chroma, L), ``tempogram`` (tempogram_win, L), ``tempo_bpm`` (L,)
    (0 where undefined), ``tempo_onehot`` (L, n_tempo_bins), ``beat_frames`` (B,) onset
    frame indices, ``beat_times`` (B,) and ``onset_times`` (O,) in seconds,
    ``rate`` (onset frames per second).  whole=False leaves out the two big ones,
    ``tempogram`` and ``tempo_onehot`` (230 MB per hour): `onset_codes` computes their
    rows block by block from ``tempo_valid`` and ``_bpm``."""
    librosa = jit_ready()
    src = _source(wave)
    sr, hop = cfg.sample_rate, cfg.onset_hop
    L = 1 + src.n // hop
    rate = sr / float(hop)
    empty = np.zeros(0, np.float64)
    if _is_silent(src):
        env = np.zeros(L, np.float32)
        an = dict(envelope=env, strength=np.zeros(L, np.float32),
                  chroma=np.zeros((cfg.n_chroma, L), np.float32),
                  tempo_bpm=np.zeros(L, np.float32), tempo_valid=np.zeros(L, bool),
                  _bpm=np.zeros(L), beat_frames=np.zeros(0, np.int64), beat_times=empty,
                  onset_times=empty, rate=rate)
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            env = _fit(_onset_envelope(src, cfg), L)

            chroma = _fit(_chroma(src, cfg), L)

            if env.any():
                bpm0, valid, bpm = _tempo_pass(env, cfg)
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
                valid, bpm = np.zeros(L, bool), np.zeros(L)
                beats = np.zeros(0, np.int64)
                onsets = empty

        scale = float(np.percentile(env, 99.0)) if env.size else 0.0
        if not scale > _EPS:
            scale = float(env.max(initial=0.0))
        strength = (np.clip(env / scale, 0.0, _ONSET_STRENGTH_CLIP) if scale > _EPS
                    else np.zeros_like(env))

        beats = np.asarray(beats, np.int64).reshape(-1)
        beats = beats[(beats >= 0) & (beats < L)]
        an = dict(envelope=env, strength=strength.astype(np.float32), chroma=chroma,
                  tempo_bpm=bpm.astype(np.float32), tempo_valid=valid, _bpm=bpm,
                  beat_frames=beats, beat_times=beats * (hop / float(sr)),
                  onset_times=np.asarray(onsets, np.float64).reshape(-1), rate=rate)
    if whole:
        an["tempogram"] = (_tempogram(env, cfg) if env.any()
                           else np.zeros((cfg.tempogram_win, L), np.float32))
        an["tempo_onehot"] = _soft_one_hot(an["_bpm"], an["tempo_valid"], cfg)
    return an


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


class _TempogramRows:
    """Rows of the tempogram (transposed) for rising onset frames, from its blocks as
    `_tempogram` computes them (the same numbers), two blocks held at a time."""

    def __init__(self, an: dict, cfg: AudioConfig):
        self.env, self.cfg = an["envelope"], cfg
        self.padded = _padded_envelope(self.env, cfg) if self.env.any() else None
        self.held = {}

    def __call__(self, idx: np.ndarray) -> np.ndarray:
        cfg, n = self.cfg, self.env.shape[0]
        out = np.zeros((idx.shape[0], cfg.tempogram_win), np.float32)
        if self.padded is None or not idx.size:
            return out
        j0, j1 = int(idx.min()) // _BLOCK_FRAMES, int(idx.max()) // _BLOCK_FRAMES
        self.held = {j: self.held[j] if j in self.held else _tempogram_block(self.padded, n, j, self.cfg)
                     for j in range(j0, j1 + 1)}
        for j, tg in self.held.items():
            sel = (idx // _BLOCK_FRAMES) == j
            out[sel] = tg.T[idx[sel] - j * _BLOCK_FRAMES]
        return out


def _onset_rows(an: dict, idx, beat, strength, cfg: AudioConfig, tg_rows=None) -> np.ndarray:
    tg = an["tempogram"].T[idx] if "tempogram" in an else tg_rows(idx)
    onehot = (an["tempo_onehot"][idx] if "tempo_onehot" in an
              else _soft_one_hot(an["_bpm"][idx], an["tempo_valid"][idx], cfg))
    out = np.concatenate([
        an["chroma"].T[idx],
        tg,
        strength[:, None],
        beat[:, None],
        onehot,
    ], axis=1).astype(np.float32)
    assert out.shape[1] == cfg.onset_dim, (out.shape, cfg.onset_dim)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def _onset_matrix(an: dict, n_frames: int, fps: float, cfg: AudioConfig) -> np.ndarray:
    return _onset_rows(an, *_onset_columns(an, n_frames, fps), cfg, _TempogramRows(an, cfg))


#: video frames per block when the onset feature is pooled to codes block by block
_CODE_BLOCK_FRAMES = 8192


def onset_codes(wave, n_frames: int, fps, cfg: AudioConfig, frames_per_code: int,
                _analysis: Optional[dict] = None) -> np.ndarray:
    """pool_to_codes(onset_features(wave, n_frames, fps, cfg), frames_per_code), the same
    numbers, without the whole (n_frames, onset_dim) matrix (153 MB for an hour) nor the
    whole tempogram: rows are built and pooled in blocks of whole codes."""
    fps = _check_frames(n_frames, fps)
    an = onset_analysis(wave, cfg, whole=False) if _analysis is None else _analysis
    idx, beat, strength = _onset_columns(an, n_frames, fps)
    tg_rows = _TempogramRows(an, cfg)
    k = int(frames_per_code)
    step = max(k, _CODE_BLOCK_FRAMES // k * k)
    parts = [pool_to_codes(_onset_rows(an, idx[a:a + step], beat[a:a + step], strength[a:a + step],
                                       cfg, tg_rows), k)
             for a in range(0, int(n_frames), step)]
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def onset_features(wave: np.ndarray, n_frames: int, fps=25,
                   cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """(n_frames, cfg.onset_dim) float32 onset feature aligned to video frames."""
    fps = _check_frames(n_frames, fps)
    return _onset_matrix(onset_analysis(wave, cfg), n_frames, fps, cfg)


def detect_beats(wave: np.ndarray, cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """Beat times in seconds (librosa.beat.beat_track on the onset envelope)."""
    return onset_analysis(wave, cfg, whole=False)["beat_times"]


def onset_times(wave: np.ndarray, cfg: AudioConfig = AudioConfig()) -> np.ndarray:
    """Onset times in seconds (librosa.onset.onset_detect on the onset envelope)."""
    return onset_analysis(wave, cfg, whole=False)["onset_times"]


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


def extract(wave, n_frames: Optional[int] = None, fps=25,
            cfg: AudioConfig = AudioConfig()) -> AudioFeatures:
    """MFCC windows and onset feature for `n_frames` video frames (default: the
    frames that cover the wave).  `wave`: an array or a WaveSource."""
    if n_frames is None:
        n = wave.n if isinstance(wave, WaveSource) else len(wave)
        n_frames = n_video_frames(n / float(cfg.sample_rate), fps)
    fps = _check_frames(n_frames, fps)
    src = _source(wave)
    return AudioFeatures(mfcc=mfcc_windows(src, n_frames, fps, cfg),
                         onset=onset_features(src, n_frames, fps, cfg), fps=fps)


def features_for(wave, n_native: int, cfg):
    """MFCC windows (n_native, 28, 12) and per-frame onset features (n_native, D) of the
    first n_native frames at the native rate, the wave zero-padded to cover them (the
    same at inference and in data preparation)."""
    feats = extract(_source(wave).padded(_cover(n_native, cfg)), n_native, NATIVE_FPS, cfg.audio)
    return feats.mfcc, feats.onset


def _cover(n_native: int, cfg) -> int:
    """Samples that cover n_native frames at the native rate (and one onset hop)."""
    return int(math.ceil(n_native / NATIVE_FPS * cfg.audio.sample_rate)) + cfg.audio.onset_hop


def pad_to_cover(wave: np.ndarray, n_native: int, cfg) -> np.ndarray:
    """The wave zero-padded to cover n_native frames at the native rate (itself when it
    does); a caller that rebinds its name to the result frees the unpadded copy."""
    need = _cover(n_native, cfg)
    if wave.shape[0] < need:
        wave = np.concatenate([wave, np.zeros(need - wave.shape[0], np.float32)])
    return wave


def motion_inputs(wave, n_native: int, cfg):
    """What the motion predictor reads: the MFCC windows of n_native frames (an
    MfccWindows, built block by block as the refinement reads them) and the onset
    features pooled to the code rate (n_codes, D).  `wave`: an array or a WaveSource
    (an AudioReader: the memory does not grow with the audio's length beyond these
    two, 12 floats per 10 ms and D floats per code, and the onset frames' few floats)."""
    src = _source(wave).padded(_cover(n_native, cfg))
    windows = MfccWindows(mfcc(src, cfg.audio), n_native, NATIVE_FPS, cfg.audio)
    return windows, onset_codes(src, n_native, NATIVE_FPS, cfg.audio, cfg.vq.downsample)
