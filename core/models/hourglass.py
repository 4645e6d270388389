"""Building blocks shared by the image models (after MRAA / FOMM).

`Hourglass` is the U-Net of the region and flow predictors: `num_blocks` encoder
blocks conv3x3-BN-ReLU-AvgPool2 and as many decoder blocks Upsample2-conv3x3-BN-ReLU,
each decoder output concatenated with the encoder feature of the same size; block i
has min(max_features, block_expansion * 2**(i+1)) channels.  The output keeps the
input size and has `out_filters` = block_expansion + in_features channels (the last
concatenation is with the input itself).  Input sides must be multiples of
2**num_blocks.

`narrow_conv2d` runs a k x k convolution with few output channels (the generator's
final 7 x 7 convolution to 3 channels) in a form oneDNN runs fast on a CPU.

Inference forms (`inference_forms()`, entered by the frame renderer): inside it, CPU
inference (no autograd, BatchNorm in eval mode) computes the same functions with less
work:
* BatchNorm right after a convolution is folded into that convolution's weights and
  bias (conv-BN-ReLU blocks, and the BN between the two convolutions of a ResBlock);
* an up block, nearest x2 upsampling then a 3 x 3 convolution, runs (on inputs of at
  least PHASE_MIN_PIXELS pixels) as one 3 x 3 convolution on the small input to
  4 x C_out channels followed by pixel_shuffle: each of the 4 output pixels of a 2 x 2
  cell sums 2 x 2 of the small input's pixels with sums of the kernel's taps (the third
  row and column of each phase kernel are 0), the same multiply-adds as before on a
  quarter of the pixels, and the upsampled copy of the input is never made.
The folded and phase weights are computed once and kept on the block until a weight or
statistic changes (tensor version) or moves.  Inputs of at most ONEDNN_MIN_VALUES
values per sample keep the plain modules, so the renderer's batch-invariance check
(pipeline.BatchInvariance) still covers every layer torch may run differently batched.
The results equal the plain forms up to float rounding (tests bound the difference);
training, evaluation and motion extraction never enter the context, so they keep their
exact numbers (make sample-model still retrains to the same bits).
"""
from __future__ import annotations

import contextlib
import math
import threading

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..regions import ALIGN_CORNERS

#: narrow_conv2d's column form is used up to this many columns x output channels
NARROW_MAX = 64
#: torch runs a one-sample convolution of at most this many input values with its native
#: kernel and a batch with oneDNN (see pipeline.BatchInvariance); smaller inputs keep the
#: plain modules inside inference_forms()
ONEDNN_MIN_VALUES = 20480
#: up blocks take the phase form on inputs of at least this many pixels: its weights are
#: 4x larger (the zero taps), which costs more than it saves on small, deep maps (paper
#: flow hourglass, 2 frames: 2048 -> 512 at 4 -> 8 px 33 ms plain, 65 ms phase; 256 -> 128
#: at 64 -> 128 px 245 ms plain, 227 ms phase)
PHASE_MIN_PIXELS = 64 * 64

_FORMS = threading.local()


@contextlib.contextmanager
def inference_forms(on: bool = True):
    """Within: CPU inference runs the blocks' inference forms (module docstring)."""
    was = getattr(_FORMS, "on", False)
    _FORMS.on = bool(on)
    try:
        yield
    finally:
        _FORMS.on = was


def _use_forms(x: torch.Tensor, *norms: nn.BatchNorm2d) -> bool:
    return (getattr(_FORMS, "on", False) and not torch.is_grad_enabled()
            and x.device.type == "cpu" and x.dim() == 4 and x[0].numel() > ONEDNN_MIN_VALUES
            and all(not n.training and n.track_running_stats and n.running_var is not None
                    for n in norms))


def _cached(block: nn.Module, name: str, tensors, make):
    """make() -> tensors, kept on `block` until one of `tensors` changes or moves."""
    key = tuple((t.data_ptr(), t._version, t.dtype) for t in tensors if t is not None)
    hit = block.__dict__.get(name)
    if hit is not None and hit[0] == key:
        return hit[1]
    with torch.no_grad():
        val = make()
    block.__dict__[name] = (key, val)
    return val


def fold_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """(weight, bias) of conv followed by eval-mode bn as one convolution."""
    inv = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    w = conv.weight * inv.view(-1, 1, 1, 1)
    b = bn.bias - bn.running_mean * inv
    if conv.bias is not None:
        b = b + conv.bias * inv
    return w, b


def phase_weights(w: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """3 x 3 weights (C_out, C_in, 3, 3) applied after nearest x2 upsampling -> weights
    (4 C_out, C_in, 3, 3) on the small input whose output, pixel_shuffle(2)'d, is the same.
    Output pixel 2i + a reads the upsampled rows 2i + a - 1 .. 2i + a + 1, i.e. small rows
    i - 1, i, i (a = 0) or i, i, i + 1 (a = 1); likewise for columns."""
    co, ci = w.shape[:2]
    taps = {0: ((0, (0,)), (1, (1, 2))), 1: ((1, (0, 1)), (2, (2,)))}   # phase: (small row, kernel rows)
    out = w.new_zeros(co, 2, 2, ci, 3, 3)
    for a in (0, 1):
        for c in (0, 1):
            for r, kr in taps[a]:
                for q, kc in taps[c]:
                    out[:, a, c, :, r, q] = w[:, :, list(kr)][:, :, :, list(kc)].sum((2, 3))
    return out.reshape(4 * co, ci, 3, 3), b.repeat_interleave(4)


def narrow_conv2d(x: torch.Tensor, conv: nn.Conv2d) -> torch.Tensor:
    """conv(x) for a square, odd, stride-1, 'same'-padded convolution with few output
    channels, computed on the CPU as one k x 1 convolution to k * C_out channels (the
    k horizontal taps become output channels) plus k shifted sums.  oneDNN runs a
    7 x 7 convolution to 3 channels at about a fifth of its usual rate (18 GFLOP/s on
    the 2-core machine, 150 ms for two 256 x 256 frames of 64 channels); the column
    form takes 62 ms.  The same sums in another order: equal up to float rounding.
    Inference only (no autograd): training runs conv(x), so that a model trains to the
    same bits however inference is computed.  Anything else (gradients, another device,
    shape or setting) is plain conv(x)."""
    k = conv.kernel_size[0]
    co = conv.out_channels
    if (torch.is_grad_enabled() or x.device.type != "cpu" or conv.kernel_size != (k, k)
            or k % 2 == 0 or k == 1
            or conv.stride != (1, 1) or conv.dilation != (1, 1) or conv.groups != 1
            or conv.padding != (k // 2, k // 2) or conv.padding_mode != "zeros"
            or k * co > NARROW_MAX or x.dim() != 4):
        return conv(x)
    p = k // 2
    w = conv.weight.permute(3, 0, 1, 2).reshape(k * co, conv.in_channels, k, 1)
    y = F.conv2d(x, w, None, padding=(p, p))                  # (B, k * co, H, W + 2p)
    B, _, H, Wp = y.shape
    W = Wp - 2 * p
    y = y.view(B, k, co, H, Wp)
    out = y[:, 0, :, :, 0:W].clone() if conv.bias is None else y[:, 0, :, :, 0:W] + conv.bias.view(1, co, 1, 1)
    for j in range(1, k):
        out.add_(y[:, j, :, :, j:j + W])
    return out


def _folded(block: nn.Module, conv: nn.Conv2d, bn: nn.BatchNorm2d, phase: bool = False):
    """fold_bn(conv, bn) (phase=True: its phase_weights), kept on `block` (`_cached`)."""
    tensors = (conv.weight, conv.bias, bn.weight, bn.bias, bn.running_mean, bn.running_var)
    if phase:
        return _cached(block, "_phase", tensors, lambda: phase_weights(*fold_bn(conv, bn)))
    return _cached(block, "_folded", tensors, lambda: fold_bn(conv, bn))


class DownBlock2d(nn.Module):
    """conv3x3 - BN - ReLU - AvgPool2."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.conv = nn.Conv2d(in_features, out_features, kernel_size=3, padding=1)
        self.norm = nn.BatchNorm2d(out_features, affine=True)

    def forward(self, x):
        if _use_forms(x, self.norm):
            w, b = _folded(self, self.conv, self.norm)
            y = F.conv2d(x, w, b, padding=self.conv.padding)
        else:
            y = self.norm(self.conv(x))
        # the ReLU works in place on the fresh BatchNorm output (same values, one pass less)
        return F.avg_pool2d(F.relu(y, inplace=True), kernel_size=2)


class UpBlock2d(nn.Module):
    """Upsample2 (nearest) - conv3x3 - BN - ReLU."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.conv = nn.Conv2d(in_features, out_features, kernel_size=3, padding=1)
        self.norm = nn.BatchNorm2d(out_features, affine=True)

    def forward(self, x):
        if x.shape[-2] * x.shape[-1] >= PHASE_MIN_PIXELS and _use_forms(x, self.norm):
            # phase form: no upsampled copy (module docstring)
            w, b = _folded(self, self.conv, self.norm, phase=True)
            return F.pixel_shuffle(F.relu(F.conv2d(x, w, b, padding=1), inplace=True), 2)
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        if _use_forms(x, self.norm):
            w, b = _folded(self, self.conv, self.norm)
            return F.relu(F.conv2d(x, w, b, padding=1), inplace=True)
        return F.relu(self.norm(self.conv(x)), inplace=True)


class SameBlock2d(nn.Module):
    """conv (same size) - BN - ReLU."""

    def __init__(self, in_features: int, out_features: int, kernel_size: int = 3):
        super().__init__()
        self.conv = nn.Conv2d(in_features, out_features, kernel_size, padding=kernel_size // 2)
        self.norm = nn.BatchNorm2d(out_features, affine=True)

    def forward(self, x):
        if _use_forms(x, self.norm):
            w, b = _folded(self, self.conv, self.norm)
            return F.relu(F.conv2d(x, w, b, padding=self.conv.padding), inplace=True)
        return F.relu(self.norm(self.conv(x)), inplace=True)


class ResBlock2d(nn.Module):
    """Pre-activation residual block: x + conv(ReLU(BN(conv(ReLU(BN(x))))))."""

    def __init__(self, features: int):
        super().__init__()
        self.norm1 = nn.BatchNorm2d(features, affine=True)
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.norm2 = nn.BatchNorm2d(features, affine=True)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x):
        if _use_forms(x, self.norm1, self.norm2):     # norm2 folded into conv1
            w, b = _folded(self, self.conv1, self.norm2)
            out = F.relu(F.conv2d(F.relu(self.norm1(x), inplace=True), w, b, padding=1), inplace=True)
            return x + self.conv2(out)
        out = self.conv1(F.relu(self.norm1(x), inplace=True))
        out = self.conv2(F.relu(self.norm2(out), inplace=True))
        return x + out


class Encoder(nn.Module):
    def __init__(self, block_expansion: int, in_features: int, num_blocks: int, max_features: int):
        super().__init__()
        blocks = []
        for i in range(num_blocks):
            cin = in_features if i == 0 else min(max_features, block_expansion * 2 ** i)
            blocks.append(DownBlock2d(cin, min(max_features, block_expansion * 2 ** (i + 1))))
        self.down_blocks = nn.ModuleList(blocks)

    def forward(self, x):
        outs = [x]
        for block in self.down_blocks:
            outs.append(block(outs[-1]))
        return outs


class Decoder(nn.Module):
    def __init__(self, block_expansion: int, in_features: int, num_blocks: int, max_features: int):
        super().__init__()
        blocks = []
        for i in reversed(range(num_blocks)):
            cin = (1 if i == num_blocks - 1 else 2) * min(max_features, block_expansion * 2 ** (i + 1))
            blocks.append(UpBlock2d(cin, min(max_features, block_expansion * 2 ** i)))
        self.up_blocks = nn.ModuleList(blocks)
        self.out_filters = block_expansion + in_features

    def forward(self, feats):
        feats = list(feats)
        out = feats.pop()
        for block in self.up_blocks:
            out = torch.cat([block(out), feats.pop()], dim=1)
        return out


class Hourglass(nn.Module):
    """U-Net: (B, in_features, H, W) -> (B, out_filters, H, W)."""

    def __init__(self, block_expansion: int, in_features: int, num_blocks: int = 5,
                 max_features: int = 1024):
        super().__init__()
        self.num_blocks = num_blocks
        self.encoder = Encoder(block_expansion, in_features, num_blocks, max_features)
        self.decoder = Decoder(block_expansion, in_features, num_blocks, max_features)
        self.out_filters = self.decoder.out_filters

    def forward(self, x):
        return self.decoder(self.encoder(x))


class AntiAliasInterpolation2d(nn.Module):
    """Downscale by `scale` with anti-aliasing (MRAA's AntiAliasInterpolation2d):
    a fixed Gaussian blur, sigma = (1/scale - 1)/2, then bilinear resampling to the
    output pixel centres (align_corners=False, so the output grid is the
    `make_grid` grid of the smaller size).  Borders are replicated, not zero padded.
    The kernel is derived from `scale` and is not saved in state dicts."""

    def __init__(self, channels: int, scale: float):
        super().__init__()
        self.scale = float(scale)
        self.channels = channels
        if self.scale == 1.0:
            self.register_buffer("weight", torch.ones(channels, 1, 1, 1), persistent=False)
            self.pad = 0
            return
        sigma = (1.0 / self.scale - 1.0) / 2.0
        size = 2 * round(sigma * 4) + 1
        t = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
        g = torch.exp(-t ** 2 / (2 * sigma ** 2))
        k = g[:, None] * g[None, :]
        k = k / k.sum()
        self.register_buffer("weight", k.expand(channels, 1, size, size).clone(), persistent=False)
        self.pad = size // 2

    def out_size(self, h: int, w: int) -> tuple[int, int]:
        return int(math.floor(h * self.scale)), int(math.floor(w * self.scale))

    def forward(self, x):
        if self.scale == 1.0:
            return x
        h, w = self.out_size(*x.shape[2:])
        out = F.pad(x, (self.pad,) * 4, mode="replicate")
        out = F.conv2d(out, self.weight.to(x.dtype), groups=self.channels)
        return F.interpolate(out, size=(h, w), mode="bilinear", align_corners=ALIGN_CORNERS)
