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

Inference copies (`inference_copy(module, dtype)`, made once by the frame renderer):
the same networks with every BatchNorm that follows a convolution folded into it
(torch's fuse_conv_bn_eval; conv-BN-ReLU blocks, and the BN between the two
convolutions of a ResBlock), up blocks (nearest x2 then 3 x 3 convolution) that also
hold the phase form, one 3 x 3 convolution on the small input to 4 x C_out channels
followed by pixel_shuffle (the same multiply-adds on a quarter of the pixels, no
upsampled copy; used on inputs of at least PHASE_MIN_PIXELS pixels), and optionally the
weights in bf16/fp16, channels-last: each block then takes its input in that dtype and
layout (a no-op for the output of the block before), so a whole hourglass runs in it
with casts only where fp32 tensors come in.  Training, evaluation and motion
extraction use the modules themselves and keep their exact numbers.
"""
from __future__ import annotations

import contextlib
import copy
import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ..regions import ALIGN_CORNERS

#: narrow_conv2d's column form is used up to this many columns x output channels
NARROW_MAX = 64
#: up blocks take the phase form on inputs of at least this many pixels: its weights are
#: 4x larger (the zero taps), which costs more than it saves on small, deep maps (paper
#: flow hourglass, 2 frames: 2048 -> 512 at 4 -> 8 px 33 ms plain, 65 ms phase; 256 -> 128
#: at 64 -> 128 px 245 ms plain, 227 ms phase)
PHASE_MIN_PIXELS = 64 * 64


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
    # in bf16/fp16 the k partial sums are added in fp32 (they are few channels, and the
    # output goes to a sigmoid and the final blend, which are fp32 anyway)
    y = y.float().contiguous()
    B, _, H, Wp = y.shape
    W = Wp - 2 * p
    y = y.view(B, k, co, H, Wp)
    out = (y[:, 0, :, :, 0:W].clone() if conv.bias is None
           else y[:, 0, :, :, 0:W] + conv.bias.float().view(1, co, 1, 1))
    for j in range(1, k):
        out.add_(y[:, j, :, :, j:j + W])
    return out


class DownBlock2d(nn.Module):
    """conv3x3 - BN - ReLU - AvgPool2."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.conv = nn.Conv2d(in_features, out_features, kernel_size=3, padding=1)
        self.norm = nn.BatchNorm2d(out_features, affine=True)

    def forward(self, x):
        # the ReLU works in place on the fresh BatchNorm output (same values, one pass less)
        return F.avg_pool2d(F.relu(self.norm(self.conv(x)), inplace=True), kernel_size=2)


class UpBlock2d(nn.Module):
    """Upsample2 (nearest) - conv3x3 - BN - ReLU."""

    def __init__(self, in_features: int, out_features: int):
        super().__init__()
        self.conv = nn.Conv2d(in_features, out_features, kernel_size=3, padding=1)
        self.norm = nn.BatchNorm2d(out_features, affine=True)

    def forward(self, x):
        x = F.interpolate(x, scale_factor=2, mode="nearest")
        return F.relu(self.norm(self.conv(x)), inplace=True)


class SameBlock2d(nn.Module):
    """conv (same size) - BN - ReLU."""

    def __init__(self, in_features: int, out_features: int, kernel_size: int = 3):
        super().__init__()
        self.conv = nn.Conv2d(in_features, out_features, kernel_size, padding=kernel_size // 2)
        self.norm = nn.BatchNorm2d(out_features, affine=True)

    def forward(self, x):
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
            self.register_buffer("weight", torch.ones(channels, 1, 1), persistent=False)
            self.pad = 0
            return
        sigma = (1.0 / self.scale - 1.0) / 2.0
        size = 2 * round(sigma * 4) + 1
        t = torch.arange(size, dtype=torch.float32) - (size - 1) / 2
        g = torch.exp(-t ** 2 / (2 * sigma ** 2))
        g = g / g.sum()
        # the 2D kernel g g^T is applied as two 1D passes: the same blur, and 29 x 29 taps
        # (scale 1/8) were 90 ms of a 128-px training step
        self.register_buffer("weight", g.expand(channels, 1, size).clone(), persistent=False)
        self.pad = size // 2

    def out_size(self, h: int, w: int) -> tuple[int, int]:
        return int(math.floor(h * self.scale)), int(math.floor(w * self.scale))

    def forward(self, x):
        if self.scale == 1.0:
            return x
        h, w = self.out_size(*x.shape[2:])
        # fp32 and NCHW whatever comes in: a depthwise convolution in bf16 (autocast, or
        # channels-last) fell on a CPU kernel that took minutes per training step (measured
        # on the AMX CPU); on 3 image channels fp32 costs next to nothing
        off = (torch.autocast(x.device.type, enabled=False) if x.device.type in ("cpu", "cuda")
               else contextlib.nullcontext())     # (the meta device has no autocast)
        with off:
            out = F.pad(x.float().contiguous(), (self.pad,) * 4, mode="replicate")
            g = self.weight.float()
            out = F.conv2d(out, g[:, :, :, None], groups=self.channels)
            out = F.conv2d(out, g[:, :, None, :], groups=self.channels)
            out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=ALIGN_CORNERS)
        return out.to(x.dtype)


# --------------------------------------------------------------------------- inference copies
_CONV_OP = None
_FUSED_OK: dict = {}


def _fused_ok(device: torch.device, dtype: torch.dtype) -> bool:
    """Whether oneDNN's fused convolutions (torch.ops.mkldnn._convolution_pointwise, what
    torch.compile uses on CPUs) run here in dtype; checked once per device and dtype."""
    global _CONV_OP
    key = (device.type, dtype)
    if key not in _FUSED_OK:
        ok = False
        if device.type == "cpu" and torch.backends.mkldnn.is_available():
            try:
                _CONV_OP = torch.ops.mkldnn._convolution_pointwise
                x = torch.ones(1, 4, 6, 6, dtype=dtype)
                w = torch.ones(4, 4, 3, 3, dtype=dtype)
                y = _CONV_OP(x, w, None, [1, 1], [1, 1], [1, 1], 1, "relu", [], None)
                y = _CONV_OP.binary(x, y, w, None, [1, 1], [1, 1], [1, 1], 1, "add", 1.0, None, [], None)
                ok = bool(y[0, 0, 2, 2] == 36 + 36)
            except (AttributeError, RuntimeError):
                ok = False
        _FUSED_OK[key] = ok
    return _FUSED_OK[key]


class InferConv(nn.Module):
    """A stride-1 convolution of an inference copy: weights folded and converted once to
    the copy's dtype and layout (`act`), its input cast to them (a no-op for the output
    of a layer before).  On a CPU with oneDNN the ReLU and a residual sum run inside the
    convolution (one pass over the output instead of three).  The input may be a list of
    parts whose channels concatenate: conv(cat(a, b)) = conv(a, W_a) + conv(b, W_b), the
    second summed onto the first inside oneDNN, so the concatenation (a slow strided copy
    in channels-last memory: 24 ms for 2 x 148 channels at 64 px) is never made."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None, padding, act, relu=False,
                 narrow: nn.Conv2d | None = None):
        super().__init__()
        dtype, self.fmt = act
        self.register_buffer("weight", weight.detach().to(dtype).contiguous(memory_format=self.fmt))
        self.register_buffer("bias", None if bias is None else bias.detach().to(dtype).clone())
        self.padding = list(padding)
        self.relu = relu
        self.narrow = narrow                  # fp32 on a CPU: narrow_conv2d's column form
        self._splits: dict = {}

    def _weights(self, channels: tuple) -> tuple:
        if len(channels) == 1:
            return (self.weight,)
        hit = self._splits.get(channels)
        if hit is None or hit[0].device != self.weight.device:
            hit = tuple(w.contiguous(memory_format=self.fmt) for w in torch.split(self.weight, list(channels), 1))
            self._splits[channels] = hit
        return hit

    def forward(self, x, residual: torch.Tensor | None = None) -> torch.Tensor:
        parts = [p.to(dtype=self.weight.dtype, memory_format=self.fmt)
                 for p in (x if isinstance(x, (list, tuple)) else [x])]
        if self.narrow is not None and len(parts) == 1 and residual is None and not self.relu:
            return narrow_conv2d(parts[0], self.narrow)
        ws = self._weights(tuple(p.shape[1] for p in parts))
        if _fused_ok(parts[0].device, parts[0].dtype):
            y, one = residual, [1, 1]
            for i, (p, w) in enumerate(zip(parts, ws)):
                unary = "relu" if self.relu and i == len(parts) - 1 else None
                b = self.bias if i == 0 else None
                if y is None:
                    y = _CONV_OP(p, w, b, self.padding, one, one, 1, unary or "none", [], None)
                else:
                    y = _CONV_OP.binary(p, y, w, b, self.padding, one, one, 1, "add", 1.0, unary, [], None)
            return y
        y = F.conv2d(parts[0], ws[0], self.bias, padding=self.padding)
        for p, w in zip(parts[1:], ws[1:]):
            y = y + F.conv2d(p, w, None, padding=self.padding)
        if residual is not None:
            y = y + residual
        return F.relu(y, inplace=True) if self.relu else y


class _InferDown(nn.Module):
    def __init__(self, conv):
        super().__init__()
        self.conv = conv

    def forward(self, x):
        return F.avg_pool2d(self.conv(x), kernel_size=2)


class _InferSame(_InferDown):
    def forward(self, x):
        return self.conv(x)


class _InferUp(nn.Module):
    """nearest x2 + conv, or on inputs of at least PHASE_MIN_PIXELS pixels the phase form
    (module docstring); takes parts (InferConv)."""

    def __init__(self, conv, phase):
        super().__init__()
        self.conv, self.phase = conv, phase

    def forward(self, x):
        parts = x if isinstance(x, (list, tuple)) else [x]
        if parts[0].shape[-2] * parts[0].shape[-1] >= PHASE_MIN_PIXELS:
            return F.pixel_shuffle(self.phase(parts), 2)
        return self.conv([F.interpolate(p, scale_factor=2, mode="nearest") for p in parts])


class _InferRes(nn.Module):
    def __init__(self, norm1, conv1, conv2, act):
        super().__init__()
        self.norm1 = copy.deepcopy(norm1).eval().to(act[0])
        self.conv1, self.conv2 = conv1, conv2

    def forward(self, x):
        x = x.to(dtype=self.conv1.weight.dtype, memory_format=self.conv1.fmt)
        return self.conv2(self.conv1(F.relu(self.norm1(x), inplace=True)), residual=x)


class _InferDecoder(nn.Module):
    """The decoder returning its last concatenation as parts [up output, input]."""

    def __init__(self, up_blocks):
        super().__init__()
        self.up_blocks = up_blocks

    def forward(self, feats):
        feats = list(feats)
        out = feats.pop()
        for block in self.up_blocks:
            out = [block(out), feats.pop()]
        return out


def _folded(conv: nn.Conv2d, bn: nn.BatchNorm2d | None = None):
    if bn is None:
        return conv.weight.detach(), None if conv.bias is None else conv.bias.detach()
    f = fuse_conv_bn_eval(copy.deepcopy(conv).eval(), copy.deepcopy(bn).eval())
    return f.weight.detach(), f.bias.detach()


def infer_conv(conv: nn.Conv2d, act, bn: nn.BatchNorm2d | None = None, relu: bool = False,
               narrow: bool = False) -> InferConv:
    """conv (followed by eval-mode bn, folded) as an InferConv in `act` = (dtype, layout)."""
    w, b = _folded(conv, bn)
    keep = None
    if narrow and act == (torch.float32, torch.contiguous_format):
        keep = copy.deepcopy(conv).requires_grad_(False)
    return InferConv(w, b, conv.padding, act, relu=relu, narrow=keep)


def _convert(m: nn.Module, act) -> nn.Module:
    if isinstance(m, DownBlock2d):
        return _InferDown(infer_conv(m.conv, act, m.norm, relu=True))
    if isinstance(m, SameBlock2d):
        return _InferSame(infer_conv(m.conv, act, m.norm, relu=True))
    if isinstance(m, UpBlock2d):
        w, b = _folded(m.conv, m.norm)
        pw, pb = phase_weights(w, b)
        return _InferUp(InferConv(w, b, (1, 1), act, relu=True), InferConv(pw, pb, (1, 1), act, relu=True))
    if isinstance(m, ResBlock2d):
        return _InferRes(m.norm1, infer_conv(m.conv1, act, m.norm2, relu=True), infer_conv(m.conv2, act), act)
    if isinstance(m, Decoder):
        return _InferDecoder(nn.ModuleList(_convert(b, act) for b in m.up_blocks))
    for name, child in list(m.named_children()):
        setattr(m, name, _convert(child, act))
    return m


def inference_copy(module: nn.Module, dtype: torch.dtype | None = None,
                   channels_last: bool = False) -> nn.Module:
    """An eval-mode copy of `module` for inference (module docstring): its blocks (conv-BN
    pairs folded with fuse_conv_bn_eval, up blocks with their phase form, hourglass
    decoders handing on parts instead of concatenations) and the networks' own
    convolutions marked by `inference_convs` become InferConvs in `dtype` (None: fp32)
    and channels-last memory (always with dtype, else when asked).  The original is
    left untouched."""
    fmt = torch.channels_last if (channels_last or dtype is not None) else torch.contiguous_format
    act = (dtype or torch.float32, fmt)
    out = copy.deepcopy(module).eval().requires_grad_(False)
    hook = getattr(out, "inference_convs", None)
    if hook is not None:
        hook(act)                               # the network's heads and final layers
    return _convert(out, act)
