"""Invisible watermark in the pixels of generated frames: embed and detect.

A key-seeded periodic tile (TILE x TILE pixels) of mid-frequency sinusoids is added
along one fixed colour direction (COLOR, mostly green-magenta: the direction in which
frames carry the least energy at these frequencies, and where the eye is least
sensitive).  Its DFT bins (a ring of spatial frequencies that survives a 50 %
downscale and H.264) are split between a sync pattern and one group per payload bit;
a bit is the sign of its group.  Groups have disjoint frequency support, so they stay
orthogonal under any cyclic shift, which is what a crop is to a periodic tile.

Detection: the frame projected on COLOR, minus its local mean, folded modulo TILE (all periods, partial
ones too, are averaged), DFT, each bin reduced to its phase (whitening; brightness and
contrast drop out), then the sync pattern is correlated over every cyclic shift by one
inverse FFT, at a few scales; the best shift decodes the bits.  A frame is marked when
the sync's z-score passes SYNC_Z and the 16-bit generator tag decodes with at most
TAG_ERRORS wrong bits.  Frames of one video share crop and scale, so `Detector` sums
their whitened spectra and whitens the sum again (a static, unmarked scene then scores
as one frame, not as many independent ones).

Why own code and not `invisible-watermark`: see README, "Provenance" (crop robustness).
No torch here.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

KEY = b"ANGIE for Blender watermark v1"
TILE = 64
#: ring of spatial frequencies in cycles per pixel: above the host's strong low
#: frequencies, below what a 50 % downscale (0.25) and H.264 remove
BAND = (0.05, 0.22)
TAG = 0xA7E1                 # generator tag: the first 16 payload bits
TAG_BITS = 16
HASH_BITS = 32
N_BITS = TAG_BITS + HASH_BITS
SYNC_SHARE = 0.25            # fraction of the ring's bins that carry the sync pattern
#: scales tried by the detector (the marked frame's size / the size it has now)
SCALES = (1.0, 0.5, 2.0)
TAG_ERRORS = 2               # wrong tag bits tolerated (probability 137 / 65536 by chance)
#: the colour direction of the mark (unit RGB vector; see the module docstring)
COLOR = np.array([0.5, -0.8, 0.33]) / np.linalg.norm([0.5, -0.8, 0.33])
#: default amplitude: RMS change per colour channel, 0..1 units (2.4 / 255: 40.5 dB PSNR
#: on 8 bits, rounding included)
AMPLITUDE = 2.4 / 255.0
#: sync z-score threshold; with the tag check the per-frame false-positive rate is
#: about TILE^2 * len(SCALES) * Q(SYNC_Z) * 137 / 2^16 (see `false_positive_rate`)
SYNC_Z = 5.0
LOCAL = 7                    # box size of the local mean removed before folding


# ----------------------------------------------------------------------------- the key
@dataclass(frozen=True)
class _Layout:
    ky: np.ndarray           # (n,) bin rows (0..TILE-1) of the half ring
    kx: np.ndarray
    group: np.ndarray        # (n,) -1: sync, 0..N_BITS-1: that bit
    phase: np.ndarray        # (n,) unit phasors of the key


def _layout() -> _Layout:
    global _LAYOUT
    if _LAYOUT is None:
        f = np.fft.fftfreq(TILE)
        fy, fx = np.meshgrid(f, f, indexing="ij")
        r = np.hypot(fy, fx)
        ky, kx = np.nonzero((r >= BAND[0]) & (r <= BAND[1]))
        # half plane: a real pattern is fixed by one bin of each conjugate pair
        fyv, fxv = f[ky], f[kx]
        half = (fyv > 0) | ((fyv == 0) & (fxv > 0))
        ky, kx = ky[half], kx[half]
        rng = np.random.default_rng(np.frombuffer(hashlib.sha256(KEY).digest(), np.uint32))
        order = rng.permutation(len(ky))
        ky, kx = ky[order], kx[order]
        n_sync = int(round(len(ky) * SYNC_SHARE))
        group = np.full(len(ky), -1, np.int64)
        group[n_sync:] = np.arange(len(ky) - n_sync) % N_BITS
        phase = np.exp(2j * np.pi * rng.random(len(ky)))
        _LAYOUT = _Layout(ky, kx, group, phase)
    return _LAYOUT


_LAYOUT: _Layout | None = None


# ----------------------------------------------------------------------------- payload
def payload_bits(job_hash: int) -> np.ndarray:
    """The N_BITS payload (+1/-1): TAG then the 32-bit job hash, most significant first."""
    value = (TAG << HASH_BITS) | (int(job_hash) & ((1 << HASH_BITS) - 1))
    return np.array([1 if (value >> (N_BITS - 1 - i)) & 1 else -1 for i in range(N_BITS)], np.int8)


def bits_value(bits) -> int:
    v = 0
    for b in bits:
        v = (v << 1) | (1 if b > 0 else 0)
    return v


def tile(job_hash: int) -> np.ndarray:
    """The TILE x TILE pattern of a payload, float32 with RMS 1."""
    lay = _layout()
    signs = np.where(lay.group < 0, 1.0, payload_bits(job_hash)[np.maximum(lay.group, 0)].astype(float))
    spec = np.zeros((TILE, TILE), np.complex128)
    spec[lay.ky, lay.kx] = lay.phase * signs
    spec[(-lay.ky) % TILE, (-lay.kx) % TILE] = np.conj(lay.phase * signs)
    t = np.fft.ifft2(spec).real
    return (t / np.sqrt(np.mean(t * t))).astype(np.float32)


class Embedder:
    """Adds the watermark of one job to display-referred float frames (H, W, 3|4)."""

    def __init__(self, job_hash: int, amplitude: float = AMPLITUDE):
        self.job_hash = int(job_hash) & ((1 << HASH_BITS) - 1)
        self.amplitude = float(amplitude)
        # sqrt(3): the whole change lies along one unit colour vector, so this is the
        # amplitude that gives `amplitude` RMS per channel
        self._tile = tile(self.job_hash) * (self.amplitude * math.sqrt(3.0))
        self._full: np.ndarray | None = None

    def pattern(self, h: int, w: int) -> np.ndarray:
        full = self._full                 # one read: writer threads share the embedder
        if full is None or full.shape[:2] != (h, w):      # (h, w, 3): compare the size only
            reps = (-(-h // TILE), -(-w // TILE))
            t = np.tile(self._tile, reps)[:h, :w]
            full = self._full = np.ascontiguousarray(t[..., None] * COLOR.astype(np.float32))
        return full

    def apply(self, image: np.ndarray) -> np.ndarray:
        """A marked copy of `image` (values in [0, 1]; alpha, if any, untouched)."""
        a = np.clip(np.asarray(image, np.float32), 0.0, 1.0)
        out = a.copy()
        out[..., :3] += self.pattern(a.shape[0], a.shape[1])
        np.clip(out, 0.0, 1.0, out=out)
        return out


# ----------------------------------------------------------------------------- detect
def project(image) -> np.ndarray:
    """(H, W) projection on COLOR of sRGB-encoded values (uint8, uint16, or float in 0..1)."""
    a = np.asarray(image)
    if a.dtype == np.uint8:
        a = a.astype(np.float32) / 255.0
    elif a.dtype == np.uint16:
        a = a.astype(np.float32) / 65535.0
    else:
        a = a.astype(np.float32, copy=False)
    if a.ndim == 2:
        return a
    if a.shape[2] >= 3:
        c = COLOR.astype(np.float32)
        return a[..., 0] * c[0] + a[..., 1] * c[1] + a[..., 2] * c[2]
    return a[..., 0]                 # grey: nothing along COLOR survives; scores as unmarked


def _resize(y: np.ndarray, factor: float) -> np.ndarray:
    """Bilinear resize by `factor` (pixel centres aligned), pure numpy."""
    h, w = y.shape
    nh, nw = max(1, int(round(h * factor))), max(1, int(round(w * factor)))

    def axis(n_in, n_out):
        x = (np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5
        x = np.clip(x, 0, n_in - 1)
        i0 = np.floor(x).astype(np.int64)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, (x - i0).astype(np.float32)

    if factor < 1.0:            # box prefilter against aliasing when shrinking
        k = int(round(1.0 / factor))
        if k > 1:
            y = _box(y, k)
    r0, r1, rf = axis(h, nh)
    c0, c1, cf = axis(w, nw)
    rows = y[r0] * (1 - rf)[:, None] + y[r1] * rf[:, None]
    return rows[:, c0] * (1 - cf) + rows[:, c1] * cf


def _box(y: np.ndarray, k: int) -> np.ndarray:
    """Mean over a k x k box (edges replicated), by cumulative sums."""
    p = k // 2
    z = np.pad(y, ((p, k - 1 - p), (p, k - 1 - p)), mode="edge").astype(np.float64)
    c = np.cumsum(np.cumsum(z, 0), 1)
    c = np.pad(c, ((1, 0), (1, 0)))
    s = c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]
    return (s / (k * k)).astype(np.float32)


def _fold(r: np.ndarray) -> np.ndarray:
    """Average of r over every TILE x TILE period (partial periods included)."""
    h, w = r.shape
    H, W = -(-h // TILE) * TILE, -(-w // TILE) * TILE
    z = np.zeros((H, W), np.float32)
    m = np.zeros((H, W), np.float32)
    z[:h, :w] = r
    m[:h, :w] = 1.0
    s = z.reshape(H // TILE, TILE, W // TILE, TILE).sum(axis=(0, 2))
    n = m.reshape(H // TILE, TILE, W // TILE, TILE).sum(axis=(0, 2))
    return s / np.maximum(n, 1.0)


def phase_spectrum(y: np.ndarray) -> np.ndarray:
    """Whitened ring bins (n,) complex of one projected image at its current scale."""
    lay = _layout()
    r = y - _box(y, LOCAL)
    F = np.fft.fft2(_fold(r))[lay.ky, lay.kx]
    return F / np.maximum(np.abs(F), 1e-12)


@dataclass
class Detection:
    found: bool
    sync_z: float            # z-score of the sync peak (about N(0,1) max over shifts without a mark)
    scale: float
    shift: tuple[int, int]
    bits: np.ndarray         # (N_BITS,) +1/-1
    bit_z: np.ndarray        # (N_BITS,) z-score per bit (sign = bit)
    frames: int = 1

    @property
    def tag_errors(self) -> int:
        return bin(bits_value(self.bits[:TAG_BITS]) ^ TAG).count("1")

    @property
    def tag_ok(self) -> bool:
        return self.tag_errors <= TAG_ERRORS

    @property
    def job_hash(self) -> int:
        return bits_value(self.bits[TAG_BITS:])

    @property
    def confidence(self) -> float:
        """1 - the probability that an unmarked input scores this well (tag included)."""
        return 1.0 - false_positive_rate(self.sync_z) if self.tag_ok else 0.0


def false_positive_rate(z: float) -> float:
    """Per-input probability that an unmarked input passes sync z >= `z` at some shift
    and scale AND decodes the tag (Gaussian null of the whitened correlation)."""
    q = 0.5 * math.erfc(z / math.sqrt(2.0))
    tag = sum(math.comb(TAG_BITS, k) for k in range(TAG_ERRORS + 1)) / 2.0 ** TAG_BITS
    return min(1.0, TILE * TILE * len(SCALES) * q) * tag


class Detector:
    """Accumulates frames (all of one video or folder: the same crop and scale) and
    decodes their watermark: `add(image)` then `result()`; `detect(image)` for one."""

    def __init__(self, scales=SCALES):
        self.scales = tuple(scales)
        self._sum = None
        self.frames = 0

    def add(self, image) -> Detection:
        """Add one frame; returns that frame's own detection."""
        y = project(image)
        specs = np.stack([phase_spectrum(y if s == 1.0 else _resize(y, 1.0 / s)) for s in self.scales])
        self._sum = specs if self._sum is None else self._sum + specs
        self.frames += 1
        return _decode(specs, self.scales, 1)

    def result(self) -> Detection:
        if self._sum is None:
            raise ValueError("no frames added")
        s = self._sum
        det = _decode(s / np.maximum(np.abs(s), 1e-12), self.scales, self.frames)
        return det


def detect(image, scales=SCALES) -> Detection:
    return Detector(scales).add(image)


def _decode(specs: np.ndarray, scales, frames: int) -> Detection:
    """specs (n_scales, n_bins) unit phasors -> the best shift and scale, and the bits."""
    lay = _layout()
    sync = lay.group < 0
    n_sync = int(sync.sum())
    best = None
    for si, Z in enumerate(specs):
        full = np.zeros((TILE, TILE), np.complex128)
        full[lay.ky[sync], lay.kx[sync]] = Z[sync] * np.conj(lay.phase[sync])
        # real part of the sum over the half ring, at every cyclic shift at once
        corr = np.fft.ifft2(full).real * (TILE * TILE)
        # null: each term is the real part of a random unit phasor (variance 1/2)
        z = corr / math.sqrt(n_sync / 2.0)
        idx = int(np.argmax(z))
        if best is None or z.flat[idx] > best[0]:
            best = (float(z.flat[idx]), si, divmod(idx, TILE))
    zmax, si, (sy, sx) = best
    Z = specs[si]
    rot = np.exp(2j * np.pi * (lay.ky * sy + lay.kx * sx) / TILE)
    terms = (Z * np.conj(lay.phase) * rot).real
    g = lay.group
    bit_sum = np.bincount(g[g >= 0], weights=terms[g >= 0], minlength=N_BITS)
    bit_n = np.bincount(g[g >= 0], minlength=N_BITS)
    bit_z = bit_sum / np.sqrt(np.maximum(bit_n, 1) / 2.0)
    bits = np.where(bit_z >= 0, 1, -1).astype(np.int8)
    det = Detection(False, zmax, float(scales[si]), (int(sy), int(sx)), bits, bit_z, frames)
    det.found = bool(zmax >= SYNC_Z and det.tag_ok)
    return det
