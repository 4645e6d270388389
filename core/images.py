"""Reference pictures in, and the sRGB transfer function.

Details: docs/ARCHITECTURE.md, "core/images.py".
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .errors import AngieInputError, input_file_size, one_line

MIN_SIDE = 32
MAX_SIDE = 16384
MAX_PIXELS = 100_000_000

_LINEAR_FORMATS = {"openexr", "hdr"}
_SUPPORTED = "PNG, JPEG, EXR or TIFF"


@dataclass(frozen=True)
class Framing:
    """How a reference picture was framed into the model's square input.

    src_w, src_h: the picture's size in pixels (after EXIF orientation).
    crop_x, crop_y, crop_w, crop_h: the centred square taken from it (pixels, origin
    top-left; crop_w == crop_h == min(src_w, src_h)).
    out_size: the side of the square the crop was resized to.
    A point (u, v) of the model's output maps back to the source picture at
    (crop_x + u * crop_w / out_size, crop_y + v * crop_h / out_size).
    """
    src_w: int
    src_h: int
    crop_x: int
    crop_y: int
    crop_w: int
    crop_h: int
    out_size: int

    @property
    def scale(self) -> float:
        """Source pixels per output pixel."""
        return self.crop_w / self.out_size


# --------------------------------------------------------------------------- sRGB
def _is_torch(x) -> bool:
    return type(x).__module__.split(".")[0] == "torch"


def srgb_to_linear(x):
    """Exact sRGB decoding (IEC 61966-2-1): x <= 0.04045 -> x / 12.92, else
    ((x + 0.055) / 1.055) ** 2.4.  numpy arrays/scalars or torch tensors; no clamping
    (negative input stays on the linear segment)."""
    if _is_torch(x):
        import torch
        hi = ((x.clamp(min=0.04045) + 0.055) / 1.055) ** 2.4
        return torch.where(x <= 0.04045, x / 12.92, hi)
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float32)
    hi = ((np.maximum(x, 0.04045) + 0.055) / 1.055) ** 2.4
    return np.where(x <= 0.04045, x / 12.92, hi).astype(x.dtype, copy=False)


def linear_to_srgb(x):
    """Exact sRGB encoding: x <= 0.0031308 -> 12.92 x, else 1.055 x ** (1/2.4) - 0.055.
    numpy arrays/scalars or torch tensors; no clamping (callers clamp)."""
    if _is_torch(x):
        import torch
        hi = 1.055 * x.clamp(min=0.0031308) ** (1.0 / 2.4) - 0.055
        return torch.where(x <= 0.0031308, x * 12.92, hi)
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.floating):
        x = x.astype(np.float32)
    hi = 1.055 * np.maximum(x, 0.0031308) ** (1.0 / 2.4) - 0.055
    return np.where(x <= 0.0031308, x * 12.92, hi).astype(x.dtype, copy=False)


# --------------------------------------------------------------------------- header
def _check_path(path: str) -> None:
    size = input_file_size(path, "reference image", "pick the picture again", f"a picture file ({_SUPPORTED})")
    if size == 0:
        raise AngieInputError(f"reference image '{path}' is an empty file (0 bytes); "
                              f"choose a valid {_SUPPORTED} picture")


def _open(path: str, config=None):
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(path, config) if config is not None else oiio.ImageInput.open(path)
    if inp is None:
        err = one_line(oiio.geterror(), 200) or "unknown format"
        raise AngieInputError(f"reference image '{path}' cannot be read as a picture ({err}); "
                              f"re-save it as {_SUPPORTED}")
    return inp


def image_info(path: str) -> tuple[int, int, int, str]:
    """(width, height, channels, format name e.g. 'png', 'jpeg', 'openexr', 'tiff')
    from the file header, without reading pixels.  Width/height are as stored (before
    EXIF orientation).  Refuses missing, folder, empty or unreadable files."""
    path = os.fspath(path)
    _check_path(path)
    inp = _open(path)
    try:
        s = inp.spec()
        return int(s.width), int(s.height), int(s.nchannels), str(inp.format_name())
    finally:
        inp.close()


def _check_size(path: str, w: int, h: int) -> None:
    if w <= 0 or h <= 0:
        raise AngieInputError(f"reference image '{path}' has zero size ({w} x {h} pixels); "
                              "choose a valid picture")
    if w < MIN_SIDE or h < MIN_SIDE:
        raise AngieInputError(f"reference image '{path}' is {w} x {h} pixels; the model needs "
                              f"at least {MIN_SIDE} x {MIN_SIDE}; use a larger picture")
    if w > MAX_SIDE or h > MAX_SIDE or w * h > MAX_PIXELS:
        raise AngieInputError(f"reference image '{path}' is {w} x {h} pixels; the limit is "
                              f"{MAX_SIDE} pixels on a side and {MAX_PIXELS // 1_000_000} "
                              "megapixels; scale it down (1024 x 1024 is plenty)")


def _reorient(a: np.ndarray, orientation: int) -> np.ndarray:
    """Apply EXIF orientation (1..8) to an (H, W, C) array so it reads as displayed."""
    if orientation == 2:
        return a[:, ::-1]
    if orientation == 3:
        return a[::-1, ::-1]
    if orientation == 4:
        return a[::-1]
    if orientation == 5:
        return a.transpose(1, 0, 2)
    if orientation == 6:
        return np.rot90(a, -1)
    if orientation == 7:
        return a[::-1, ::-1].transpose(1, 0, 2)
    if orientation == 8:
        return np.rot90(a, 1)
    return a


def _is_linear(fmt_name: str, colorspace: str, is_float: bool) -> bool:
    cs = colorspace.lower()
    if cs:
        return "lin" in cs or cs in ("acescg", "aces2065-1", "scene_linear")
    return fmt_name in _LINEAR_FORMATS or is_float


# --------------------------------------------------------------------------- load
@dataclass
class _Pixels:
    """A picture as read: pixels (H, W, C) as stored (reoriented for display) and how
    to read them (scale to [0, 1], alpha channel, straight or premultiplied, linear)."""
    data: np.ndarray
    scale: float
    colour_chs: list
    alpha_ch: int
    straight: bool
    linear: bool


def _read_pixels(path: str) -> _Pixels:
    import OpenImageIO as oiio

    _check_path(path)
    # Ask for straight (unassociated) alpha where the format stores it so (PNG, TIFF);
    # the spec then says oiio:UnassociatedAlpha = 1.  EXR data stays premultiplied.
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)
    inp = _open(path, config)
    try:
        spec = inp.spec()
        w, h, nch = int(spec.width), int(spec.height), int(spec.nchannels)
        _check_size(path, w, h)  # header only: no pixel has been read yet
        if nch < 1:
            raise AngieInputError(f"reference image '{path}' has no colour channels; "
                                  f"re-save it as {_SUPPORTED}")
        fmt_name = str(inp.format_name())
        base = spec.format.basetype
        if base == oiio.UINT8:
            read_fmt, scale = "uint8", 255.0
        elif base == oiio.UINT16:
            read_fmt, scale = "uint16", 65535.0
        else:
            read_fmt, scale = "float", 1.0
        is_float = base in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE)
        colorspace = spec.get_string_attribute("oiio:ColorSpace", "")
        straight = spec.get_int_attribute("oiio:UnassociatedAlpha", 0) == 1
        alpha_ch = int(spec.alpha_channel)
        orientation = spec.get_int_attribute("Orientation", 1)
        try:
            pixels = inp.read_image(0, 0, 0, nch, read_fmt)
        except MemoryError:
            raise AngieInputError(f"reference image '{path}' ({w} x {h}) does not fit in "
                                  "memory; scale it down") from None
        err = inp.geterror() if inp.has_error else ""
        if pixels is None or err:
            err = one_line(err or oiio.geterror(), 200) or "no pixel data"
            raise AngieInputError(f"reference image '{path}' is damaged or truncated ({err}); "
                                  f"re-save it as {_SUPPORTED}")
    finally:
        inp.close()

    pixels = np.asarray(pixels)
    if pixels.ndim == 2:
        pixels = pixels[:, :, None]
    if pixels.ndim != 3 or pixels.shape[0] != h or pixels.shape[1] != w:
        raise AngieInputError(f"reference image '{path}' has an unsupported layout "
                              f"(deep or volume image); re-save it as {_SUPPORTED}")
    # channels: colour (1 = grey or 3 = RGB) and optional alpha
    if alpha_ch < 0 or alpha_ch >= nch:
        alpha_ch = 1 if nch == 2 else -1   # grey + alpha; otherwise extra channels (Z, ...) are ignored
    colour_chs = [c for c in range(nch) if c != alpha_ch][:3]
    if len(colour_chs) == 2:
        colour_chs = colour_chs[:1]
    return _Pixels(_reorient(pixels, orientation), scale, colour_chs, alpha_ch, straight,
                   _is_linear(fmt_name, colorspace, is_float))


def _display_channels(px: _Pixels, crop: np.ndarray, size: int | None = None) -> list:
    """The display-referred colour channels of `crop` (a cut of px.data) as float32 torch
    tensors in [0, 1], over white, resized to size x size when given."""
    import torch
    import torch.nn.functional as F

    def channel(c: int):
        a = np.ascontiguousarray(crop[:, :, c])
        t = torch.from_numpy(a).to(torch.float32)
        if px.scale != 1.0:
            t /= px.scale
        return torch.nan_to_num_(t, nan=0.0, posinf=1.0, neginf=0.0)

    alpha = channel(px.alpha_ch).clamp_(0.0, 1.0) if px.alpha_ch >= 0 else None
    side = crop.shape[0]
    out = []
    for c in px.colour_chs:
        t = channel(c)
        if alpha is not None:
            if px.straight:
                t.mul_(alpha)
            t.add_(1.0 - alpha)          # over white: (premultiplied) c + (1 - a) * 1
        if px.linear:
            t = linear_to_srgb(t)
        t.clamp_(0.0, 1.0)
        if size is not None and side != size:
            t = F.interpolate(t[None, None], size=(size, size), mode="bilinear",
                              align_corners=False, antialias=side > size)[0, 0]
            t.clamp_(0.0, 1.0)
        out.append(t)
    return out * 3 if len(out) == 1 else out


def load_reference(path, size: int):
    """Read a reference picture -> (tensor (1, 3, size, size) float32 sRGB-encoded in
    [0, 1], Framing).  See the module docstring for colour, alpha and framing rules."""
    import torch

    path = os.fspath(path)
    size = int(size)
    if size < 1:
        raise ValueError(f"size must be positive, got {size}")
    px = _read_pixels(path)
    src_h, src_w = px.data.shape[:2]
    side = min(src_w, src_h)
    cx, cy = (src_w - side) // 2, (src_h - side) // 2
    out = _display_channels(px, px.data[cy:cy + side, cx:cx + side], size)
    del px
    img = torch.stack(out, 0)[None].contiguous()
    framing = Framing(src_w=int(src_w), src_h=int(src_h), crop_x=int(cx), crop_y=int(cy),
                      crop_w=int(side), crop_h=int(side), out_size=size)
    return img, framing


def read_picture(path) -> np.ndarray:
    """A whole picture, uncut, as load_reference sees it: (H, W, 3) uint8 display sRGB over
    white (for data preparation's own crops of footage frames)."""
    path = os.fspath(path)
    px = _read_pixels(path)
    chans = _display_channels(px, px.data)
    import torch
    return (torch.stack(chans, -1).numpy() * 255.0 + 0.5).astype(np.uint8)
