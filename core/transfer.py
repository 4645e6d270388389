"""Motion from a driving video: MRAA's relative transfer onto the reference's regions.

The region predictor reads every frame of the video (decoded with PyAV, cut and sized
as `images.load_reference` cuts a picture); each region's change since the video's
first frame is carried over: mu = mu_ref + (mu_t - mu_1) and, in the Cholesky form,
L = L_t L_1^-1 L_ref (MRAA's A_t A_1^-1 A_ref): a product of lower-triangular factors
with positive diagonals is one again, so the result is a valid region without an SVD.
"""
from __future__ import annotations

import math
import os

import numpy as np
import torch

from .errors import AngieInputError


def _refuse(path, why):
    return AngieInputError(f"driving video '{path}' {why}; give a video file (mp4, mov, mkv, webm) "
                           "with a picture track")


def probe_driving(path) -> None:
    """Refuse a video without a readable picture track before any model is loaded."""
    import av
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise AngieInputError(f"driving video '{path}' does not exist; give the path of a video file")
    try:
        with av.open(path, mode="r") as c:
            if not c.streams.video:
                raise _refuse(path, "has no video stream")
    except AngieInputError:
        raise
    except Exception as e:  # noqa: BLE001 - whatever FFmpeg says, it is not a video we can read
        raise _refuse(path, f"cannot be opened ({type(e).__name__})") from None


def read_driving(path, size: int, fps: float, frames: int | None = None,
                 max_seconds: float = 1200.0) -> torch.Tensor:
    """The video's pictures at the output rate -> (N, 3, size, size) float32 sRGB in
    [0, 1].  Output frame n (time n / fps) shows the last video frame that began by
    then; N covers the video (or is `frames`)."""
    import av
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise AngieInputError(f"driving video '{path}' does not exist; give the path of a video file")
    try:
        container = av.open(path, mode="r")
    except Exception as e:  # noqa: BLE001 - whatever FFmpeg says, it is not a video we can read
        raise _refuse(path, f"cannot be opened ({type(e).__name__})") from None
    pics, times = [], []
    try:
        if not container.streams.video:
            raise _refuse(path, "has no video stream")
        vs = container.streams.video[0]
        rate = float(vs.average_rate) if vs.average_rate else 25.0
        t0 = None
        try:
            for i, frame in enumerate(container.decode(vs)):
                t = frame.time if frame.time is not None else i / rate
                t0 = t if t0 is None else t0
                if times and t - t0 <= times[-1]:
                    continue                    # a repeated timestamp: keep the first frame
                if t - t0 > max_seconds:
                    raise AngieInputError(f"driving video '{path}' is longer than the limit of "
                                          f"{max_seconds:g} s; cut it shorter")
                times.append(t - t0)
                pics.append(_square(frame.to_ndarray(format="rgb24"), size))
                if frames and math.floor(times[-1] * fps + 1e-6) >= frames:
                    break
        except AngieInputError:
            raise
        except Exception as e:  # noqa: BLE001
            if not pics:
                raise _refuse(path, f"has no decodable picture ({type(e).__name__})") from None
    finally:
        container.close()
    if not pics:
        raise _refuse(path, "has no picture")
    dt = times[-1] - times[-2] if len(times) > 1 else 1.0 / rate
    n_out = int(frames) if frames else max(1, int(math.ceil((times[-1] + dt) * fps - 1e-6)))
    tv = np.asarray(times)
    idx = np.searchsorted(tv, np.arange(n_out) / fps + 1e-6, side="right") - 1
    return torch.stack([pics[i] for i in np.clip(idx, 0, len(pics) - 1)])


def _square(rgb: np.ndarray, size: int) -> torch.Tensor:
    """Centre square, area-weighted resize on the sRGB values (as load_reference)."""
    h, w = rgb.shape[:2]
    side = min(h, w)
    y, x = (h - side) // 2, (w - side) // 2
    t = torch.from_numpy(np.ascontiguousarray(rgb[y:y + side, x:x + side])).permute(2, 0, 1)[None].float() / 255.0
    if side != size:
        t = torch.nn.functional.interpolate(t, size=(size, size), mode="bilinear",
                                            align_corners=False, antialias=side > size)
    return t[0].clamp_(0.0, 1.0)


@torch.inference_mode()
def driving_regions(model, pictures: torch.Tensor, batch: int = 16):
    """The region predictor on each picture -> mu (N, K, 2), Lp (N, K, 3)."""
    dev = next(model.region_predictor.parameters()).device
    mus, Lps = [], []
    for s in range(0, pictures.shape[0], batch):         # as FrameRenderer reads the reference
        r = model.region_predictor(pictures[s:s + batch].to(dev))
        mus.append(r["mu"])
        Lps.append(r["Lp"])
    return torch.cat(mus), torch.cat(Lps)


def relative_transfer(mu_d, Lp_d, mu0, Lp0):
    """Driving regions (N, K, .) and the reference's (K, .) -> the reference moved as the
    driver moves relative to its first frame."""
    from .regions import L_matrix
    mu = mu0[None] + (mu_d - mu_d[:1])
    L = L_matrix(Lp_d) @ torch.linalg.inv(L_matrix(Lp_d[:1])) @ L_matrix(Lp0)[None]
    Lp = torch.stack([L[..., 0, 0], L[..., 1, 0], L[..., 1, 1]], -1)
    return mu.clamp(-1.0, 1.0), Lp


def motion_from_video(model, path, mu0, Lp0, fps: float, frames: int | None = None,
                      max_seconds: float = 1200.0):
    """The whole transfer -> mu (N, K, 2), Lp (N, K, 3) at the output rate."""
    pics = read_driving(path, model.cfg.image_size, fps, frames, max_seconds)
    mu_d, Lp_d = driving_regions(model, pics)
    return relative_transfer(mu_d, Lp_d, mu0.to(mu_d.device), Lp0.to(mu_d.device))
