"""`python -m core verify PATH`: is this frame, folder of frames or video generated?

Reads the pixels (the watermark of core/watermark.py) and the metadata (core/provenance.py)
and says what each tells, and when they disagree.  Exit status: 0 watermark found,
1 not found, 2 bad input (one line on stderr, from core/cli.py).
A folder's frames (or a video's) are also decoded together: they share crop and
scale, so the sum of their spectra is more certain than any one frame.
No torch here.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys

import numpy as np

from . import watermark as wm
from .errors import AngieInputError
from .provenance import VIDEO_EXTS, read_metadata

FRAME_EXTS = (".png", ".exr", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".bmp")


def _one(msg: str) -> str:
    return " ".join(str(msg).split())[:200]


@contextlib.contextmanager
def _quiet_stderr():
    """libpng prints its own 'libpng error: ...' line on the C stderr before OpenImageIO
    reports the error; verify's error must be one line, so fd 2 is muted meanwhile."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):
        yield
        return
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
            yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


def read_frame(path: str) -> np.ndarray:
    """Float32 (H, W, C) display-referred values in [0, 1] (linear EXR data encoded to sRGB)."""
    with _quiet_stderr():
        return _read_frame(path)


def _read_frame(path: str) -> np.ndarray:
    import OpenImageIO as oiio

    from .images import linear_to_srgb
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise AngieInputError(f"'{path}' is not a readable image ({_one(oiio.geterror()) or 'unknown format'}); "
                              "give a PNG or EXR frame, a folder of frames or an MP4")
    try:
        spec = inp.spec()
        a = inp.read_image(0, 0, 0, min(spec.nchannels, 3), "float")
        if a is None:
            raise AngieInputError(f"'{path}' is damaged: its pixels cannot be read ({_one(inp.geterror())}); "
                                  "give an intact frame")
        linear = spec.format.basetype in (oiio.HALF, oiio.FLOAT, oiio.DOUBLE) or \
            "lin" in spec.get_string_attribute("oiio:ColorSpace").lower()
    finally:
        inp.close()
    a = np.asarray(a, np.float32)
    if a.ndim == 2:
        a = a[:, :, None]
    if linear:
        a = linear_to_srgb(np.maximum(a, 0.0))
    return np.clip(a, 0.0, 1.0)


def frames_in(folder: str) -> list[str]:
    """The frame files of a folder (a job folder's frames/ when it has one), sorted."""
    sub = os.path.join(folder, "frames")
    if os.path.isdir(sub):
        folder = sub
    names = sorted(n for n in os.listdir(folder)
                   if not n.startswith(".") and os.path.splitext(n)[1].lower() in FRAME_EXTS)
    return [os.path.join(folder, n) for n in names]


def _video_frames(path: str, limit: int):
    import av
    try:
        with av.open(path) as c:
            if not c.streams.video:
                raise AngieInputError(f"'{path}' has no video stream; give a video, a frame or a folder")
            for i, frame in enumerate(c.decode(video=0)):
                if i >= limit:
                    break
                yield frame.to_ndarray(format="rgb24")
    except (av.FFmpegError, ValueError) as e:
        raise AngieInputError(f"'{path}' is not a readable video ({type(e).__name__}: {_one(e)[:100]}); "
                              "give an intact MP4, a frame or a folder of frames") from None


def verify(path, max_frames: int = 250) -> dict:
    """{found, detection (aggregate), frames, frames_found, payload_ok, metadata, source,
    warnings} for a frame, a folder of frames or a video."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise AngieInputError(f"'{path}' does not exist; give a frame, a folder of frames or a video")
    det = wm.Detector()
    per = []
    meta_from = path
    if os.path.isdir(path):
        files = frames_in(path)
        if not files:
            raise AngieInputError(f"folder '{path}' holds no frames (PNG, EXR, JPEG, TIFF); give a folder "
                                  "of frames, a frame or a video")
        if len(files) > max_frames:      # evenly spread over the sequence
            files = [files[i] for i in np.linspace(0, len(files) - 1, max_frames).round().astype(int)]
        meta_from = files[0]
        for f in files:
            per.append(det.add(read_frame(f)))
    elif os.path.getsize(path) == 0:
        raise AngieInputError(f"'{path}' is an empty file (0 bytes); give a frame, a folder of frames or a video")
    elif os.path.splitext(path)[1].lower() in VIDEO_EXTS:
        for f in _video_frames(path, max_frames):
            per.append(det.add(f))
        if not per:
            raise AngieInputError(f"video '{path}' has no frames; give a video with pictures")
    else:
        per.append(det.add(read_frame(path)))
    agg = det.result() if len(per) > 1 else per[0]
    meta = read_metadata(meta_from)
    found = bool(agg.found)
    warnings = []
    if meta:
        if found and meta.get("job_hash") and meta["job_hash"] != f"{agg.job_hash:08x}":
            warnings.append(f"metadata and watermark disagree: metadata job hash {meta['job_hash']}, "
                            f"watermark job hash {agg.job_hash:08x} (edited metadata, or frames of another job)")
        if found and meta.get("watermark") == "off":
            warnings.append("metadata says the watermark was off, but the pixels carry one")
        if not found and meta.get("watermark", "on") == "on":
            warnings.append("metadata says ANGIE generated this with a watermark, but none was found "
                            "(the pixels were edited heavily, or the metadata was copied)")
    elif found:
        warnings.append("the watermark is present but the metadata is missing (stripped or re-encoded)")
    return {"found": found, "detection": agg, "frames": len(per),
            "frames_found": sum(d.found for d in per), "metadata": meta, "warnings": warnings,
            "payload_ok": found}


def report_lines(path: str, r: dict) -> list[str]:
    d: wm.Detection = r["detection"]
    n = r["frames"]
    what = f"{n} frames" if n > 1 else "1 frame"
    if r["found"]:
        lines = [f"verify: {path}: watermark FOUND ({what}; {r['frames_found']} of {n} on their own): "
                 f"generator tag {wm.bits_value(d.bits[:wm.TAG_BITS]):04x}, job hash {d.job_hash:08x}, "
                 f"confidence {d.confidence:.6f} (chance of an unmarked input scoring this: "
                 f"{wm.false_positive_rate(d.sync_z):.1e}; sync z {d.sync_z:.1f}, scale {d.scale:g}, "
                 f"shift {d.shift[0]},{d.shift[1]})"]
    else:
        lines = [f"verify: {path}: watermark NOT found ({what}; best sync z {d.sync_z:.1f}, "
                 f"threshold {wm.SYNC_Z:g}; tag errors {d.tag_errors})"]
    m = r["metadata"]
    if m:
        lines.append(f"metadata: {m.get('generator', '?')}; job hash {m.get('job_hash', '?')}; created "
                     f"{m.get('created', '?')}; watermark {m.get('watermark', '?')}; source type "
                     f"{m.get('digital_source_type', '?').rsplit('/', 1)[-1]}; model sha256 "
                     f"{m.get('model_sha256', '?')[:16]}...")
    else:
        lines.append("metadata: none")
    lines += [f"warning: {w}" for w in r["warnings"]]
    return lines


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core verify",
                                description="Say whether a frame, a folder of frames or a video carries "
                                            "ANGIE's watermark and metadata (exit 0 found, 1 not found, "
                                            "2 bad input).")
    p.add_argument("path", help="a frame (PNG, EXR, ...), a folder of frames (or a job folder) or a video")
    p.add_argument("--max-frames", type=int, default=250,
                   help="frames read from a folder or a video (evenly spread; default 250)")
    a = p.parse_args(argv)
    if a.max_frames < 1:
        raise AngieInputError(f"--max-frames {a.max_frames} must be at least 1")
    r = verify(a.path, a.max_frames)
    for line in report_lines(a.path, r):
        print(line)
    return 0 if r["found"] else 1
