"""Datasets of talking-speaker videos: `python -m core prepare` and the clip loader.

Details: docs/ARCHITECTURE.md, "core/training/data.py".
"""
from __future__ import annotations

import argparse
import fnmatch
import hashlib
import json
import math
import os
import re
import shutil
import sys
import time
from dataclasses import dataclass

import numpy as np

from ..config import ModelConfig, load_config
from ..framerate import NATIVE_FPS
from ..errors import AngieCancelled, AngieInputError

INDEX_FORMAT = "angie-dataset"
INDEX_VERSION = 1
VIDEO_EXTS = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".bmp")
AUDIO_EXTS = (".wav", ".flac", ".ogg", ".mp3", ".m4a", ".aac", ".opus")
TEST_FRACTION = 0.1
_BATCH = 32                       # frames resized per torch call


def _log(msg: str) -> None:
    print(f"prepare: {msg}", file=sys.stderr, flush=True)


class Skip(Exception):
    """A source that cannot be used; the message is the reason (one line)."""


# ----------------------------------------------------------------------------- clips

def n_clips(n_frames: int, clip_frames: int, clip_stride: int) -> int:
    """Clips of `clip_frames` every `clip_stride` frames in a video of n_frames."""
    if n_frames < clip_frames:
        return 0
    return (n_frames - clip_frames) // clip_stride + 1


def clip_starts(n_frames: int, clip_frames: int, clip_stride: int) -> list[int]:
    return [i * clip_stride for i in range(n_clips(n_frames, clip_frames, clip_stride))]


# ----------------------------------------------------------------------------- split

def split_videos(videos: list[dict], seed: int = 0, test_fraction: float = TEST_FRACTION) -> dict:
    """{id: 'train'|'test'} for videos [{'id', 'speaker'}]: by video, seeded, see the
    module docstring.  Depends only on the ids, speakers and seed."""
    ids = sorted(v["id"] for v in videos)
    speaker = {v["id"]: v["speaker"] for v in videos}
    n = len(ids)
    if n == 0:
        return {}
    n_test = 0 if n < 2 or test_fraction <= 0 else max(1, int(round(test_fraction * n)))
    rng = np.random.default_rng(int(seed))
    by_spk: dict[str, list[str]] = {}
    for i in ids:
        by_spk.setdefault(speaker[i], []).append(i)
    spk_order = sorted(by_spk)
    spk_order = [spk_order[j] for j in rng.permutation(len(spk_order))]
    queues = {s: [by_spk[s][j] for j in rng.permutation(len(by_spk[s]))] for s in spk_order}
    test: list[str] = []
    # round-robin over speakers, keeping one video per speaker in train
    while len(test) < n_test:
        took = False
        for s in spk_order:
            if len(test) >= n_test:
                break
            if len(queues[s]) > 1:
                test.append(queues[s].pop())
                took = True
        if not took:
            break
    if len(test) < n_test:      # every speaker is down to one video: take from those
        rest = [q[0] for s, q in queues.items() if q and q[0] not in test]
        rest = sorted(rest)
        for j in rng.permutation(len(rest)):
            if len(test) >= n_test:
                break
            test.append(rest[j])
    tset = set(test)
    return {i: ("test" if i in tset else "train") for i in ids}


# ----------------------------------------------------------------------------- framing

def parse_crop(text: str | None):
    if text is None:
        return None
    try:
        x, y, w, h = (int(round(float(v))) for v in text.split(","))
    except ValueError:
        raise AngieInputError(f"--crop '{text}' is not x,y,w,h in pixels, e.g. 420,0,1080,1080") from None
    if w <= 0 or h <= 0:
        raise AngieInputError(f"--crop '{text}': width and height must be positive")
    return x, y, w, h


def square_box(width: int, height: int, crop=None) -> tuple[int, int, int]:
    """(x0, y0, side) of the square taken from a width x height picture."""
    if crop is None:
        side = min(width, height)
        return (width - side) // 2, (height - side) // 2, side
    x, y, w, h = crop
    side = max(w, h)
    return x + (w - side) // 2, y + (h - side) // 2, side


def cut_square(img: np.ndarray, box) -> np.ndarray:
    """(H, W, 3) -> (side, side, 3); outside the picture the edge pixels repeat."""
    x0, y0, side = box
    H, W = img.shape[:2]
    if x0 >= 0 and y0 >= 0 and x0 + side <= W and y0 + side <= H:
        return img[y0:y0 + side, x0:x0 + side]
    pad = ((max(0, -y0), max(0, y0 + side - H)), (max(0, -x0), max(0, x0 + side - W)), (0, 0))
    padded = np.pad(img, pad, mode="edge")
    ys, xs = y0 + pad[0][0], x0 + pad[1][0]
    ys, xs = min(max(ys, 0), padded.shape[0] - side), min(max(xs, 0), padded.shape[1] - side)
    return padded[ys:ys + side, xs:xs + side]


def resize_frames(frames: list[np.ndarray], size: int) -> np.ndarray:
    """Square uint8 frames (side, side, 3) -> uint8 (n, size, size, 3), with the filter of
    images.load_reference (bilinear, anti-aliased when shrinking, on sRGB values)."""
    import torch
    import torch.nn.functional as F
    a = np.stack(frames)
    if a.shape[1] == size and a.shape[2] == size:
        return np.ascontiguousarray(a, np.uint8)
    t = torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).to(torch.float32) / 255.0
    side = a.shape[1]
    t = F.interpolate(t, size=(size, size), mode="bilinear", align_corners=False,
                      antialias=side > size).clamp_(0.0, 1.0)
    return (t * 255.0 + 0.5).floor_().to(torch.uint8).permute(0, 2, 3, 1).contiguous().numpy()


def to_uint8(t) -> np.ndarray:
    """A (1, 3, S, S) float tensor in [0, 1] -> (S, S, 3) uint8 (rounded)."""
    import torch
    return (t[0].permute(1, 2, 0).clamp(0, 1) * 255.0 + 0.5).floor().to(torch.uint8).numpy()


# ----------------------------------------------------------------------------- frames writer

class _FrameSink:
    """Appends uint8 (S, S, 3) frames to a raw file; `finish` turns it into frames.npy."""

    def __init__(self, folder: str, size: int, limit: int | None = None, pose=None):
        self.size = size
        self.pose = pose            # a joints2d.PoseTracker fed each square at source size, or None
        self.raw_path = os.path.join(folder, "frames.raw")
        self.f = open(self.raw_path, "wb")
        self.n = 0
        self.limit = limit
        self.pending: list[np.ndarray] = []
        self.pending_repeat: list[int] = []

    def full(self) -> bool:
        return self.limit is not None and self.n >= self.limit

    def add(self, square: np.ndarray, repeat: int) -> None:
        """One source frame (already cut square) shown for `repeat` output frames."""
        if repeat <= 0:
            return
        if self.pose is not None:
            self.pose.add(square, repeat)
        self.pending.append(square)
        self.pending_repeat.append(repeat)
        # resize in batches of at most _BATCH frames and about 4 M source pixels (HD sources)
        if len(self.pending) >= _BATCH or len(self.pending) * square.shape[0] * square.shape[1] >= 4_000_000:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        out = resize_frames(self.pending, self.size)
        for img, r in zip(out, self.pending_repeat):
            for _ in range(r):
                if self.full():
                    break
                self.f.write(img.tobytes())
                self.n += 1
        self.pending, self.pending_repeat = [], []

    def finish(self, n_keep: int, path: str) -> None:
        self.flush()
        self.f.close()
        n_keep = min(n_keep, self.n)
        shape = (n_keep, self.size, self.size, 3)
        arr = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=shape)
        frame_bytes = self.size * self.size * 3
        with open(self.raw_path, "rb") as f:
            chunk = 256
            for a in range(0, n_keep, chunk):
                b = min(n_keep, a + chunk)
                buf = f.read((b - a) * frame_bytes)
                arr[a:b] = np.frombuffer(buf, np.uint8).reshape(b - a, self.size, self.size, 3)
        arr.flush()
        del arr
        os.remove(self.raw_path)


# ----------------------------------------------------------------------------- sources

@dataclass
class Source:
    kind: str          # "video" | "frames"
    path: str          # the video file or the frame folder's parent (the clip folder)
    vid: str
    speaker: str
    audio: str | None = None
    # a video's part (seconds into the file; end None: to its end) and, for a video whose
    # speech was recorded apart (a sound strip beside a movie strip), that sound file and
    # the second of it that plays with the part's first frame
    start_s: float = 0.0
    end_s: float | None = None
    sound: str | None = None
    sound_start_s: float = 0.0

    def span(self) -> dict:
        """The part and sound of a video as prepare records them ({} for a whole video
        with its own sound)."""
        out = {}
        if self.start_s or self.end_s is not None:
            out.update({"start_s": float(self.start_s), "end_s": self.end_s})
        if self.sound:
            out.update({"sound": self.sound, "sound_start_s": float(self.sound_start_s)})
        return out


def _natural_key(s: str):
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", s)]


def _safe_id(rel: str) -> str:
    rel = rel.replace(os.sep, "/").strip("/")
    s = "__".join(rel.split("/"))
    s = re.sub(r"[^A-Za-z0-9_.-]", "_", s)
    return s or "video"


def find_sources(src: str) -> tuple[list[Source], list[dict]]:
    """Every video file and frame folder under `src`; (sources, skipped)."""
    src = os.path.abspath(src)
    if not os.path.isdir(src):
        raise AngieInputError(f"--src '{src}' is not a folder; give the folder that holds the videos")
    found: list[Source] = []
    skipped: list[dict] = []
    root_name = os.path.basename(src.rstrip(os.sep)) or "speaker"
    for dirpath, dirnames, filenames in os.walk(src):
        dirnames.sort(key=_natural_key)
        rel_dir = os.path.relpath(dirpath, src)
        if "frames" in dirnames and os.path.isdir(os.path.join(dirpath, "frames")):
            dirnames.remove("frames")
            audios = sorted(f for f in filenames if f.lower().endswith(AUDIO_EXTS))
            rel = rel_dir if rel_dir != "." else root_name
            parent = os.path.basename(os.path.dirname(dirpath)) if rel_dir != "." else root_name
            if rel_dir != "." and os.path.dirname(rel_dir) == "":
                parent = root_name
            if not audios:
                skipped.append({"source": rel, "reason": "no audio track (no audio file beside frames/)"})
            else:
                named = [a for a in audios if os.path.splitext(a)[0].lower() == "audio"]
                if len(audios) > 1 and len(named) != 1:
                    skipped.append({"source": rel, "reason": f"unreadable: {len(audios)} audio files "
                                    "beside frames/ and none is named audio.*"})
                else:
                    audio = named[0] if len(audios) > 1 else audios[0]
                    found.append(Source("frames", dirpath, _safe_id(rel), parent,
                                        os.path.join(dirpath, audio)))
        for fn in sorted(filenames, key=_natural_key):
            if fn.lower().endswith(VIDEO_EXTS):
                rel = os.path.normpath(os.path.join(rel_dir, os.path.splitext(fn)[0]))
                speaker = os.path.basename(dirpath) if rel_dir != "." else root_name
                found.append(Source("video", os.path.join(dirpath, fn), _safe_id(rel), speaker))
    unique_ids(found)                     # a.mp4 and a.mov in one folder
    return found, skipped


def unique_ids(sources: list[Source]) -> list[Source]:
    """Make the sources' ids unique in place: the first keeps its id, later ones get
    _1, _2, ... (two files of one name, or two parts of one file)."""
    seen: dict[str, int] = {}
    for s in sources:
        if s.vid in seen:
            seen[s.vid] += 1
            s.vid = f"{s.vid}_{seen[s.vid]}"
        else:
            seen[s.vid] = 0
    return sources


def _meta_has_joints(s: Source) -> bool:
    """Whether a frame folder's meta.json carries `joints_2d` (synthetic footage)."""
    if s.kind != "frames":
        return False
    try:
        with open(os.path.join(s.path, "meta.json"), encoding="utf-8") as f:
            return '"joints_2d"' in f.read()
    except OSError:
        return False


def _runs_pose(s: Source, pose: bool) -> bool:
    """Whether `prepare --pose` runs MediaPipe on s: not on footage with its own joints."""
    return pose and not _meta_has_joints(s)


def _signature(s: Source, cfg: ModelConfig, crop, frames_fps: float, pose: bool = False) -> str:
    def stat(p):
        st = os.stat(p)
        return [p, st.st_size, st.st_mtime_ns]
    parts = {"kind": s.kind, "size": cfg.image_size, "audio": cfg.audio.feature_dict(),
             "crop": crop, "frames_fps": frames_fps, "version": INDEX_VERSION}
    if _runs_pose(s, pose):
        from .joints2d import SOURCE
        parts["pose"] = SOURCE      # prepared with --pose: redone with or without it
    if s.kind == "video":
        parts["files"] = [stat(s.path)] + ([stat(s.sound)] if s.sound else [])
        if s.span():
            parts["span"] = s.span()
    else:
        fdir = os.path.join(s.path, "frames")
        names = sorted(os.listdir(fdir))
        st = os.stat(fdir)
        parts["files"] = [stat(s.audio), [fdir, len(names), st.st_mtime_ns,
                                          names[:1], names[-1:]]]
        meta = os.path.join(s.path, "meta.json")
        if os.path.exists(meta):
            parts["files"].append(stat(meta))
            if _meta_has_joints(s):
                parts["joints"] = 1         # prepared with joints.npy
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:20]


# ----------------------------------------------------------------------------- decoding

def _decode_video(path: str, size: int, crop, sink: _FrameSink, fps_out: float, check=None,
                  start_s: float = 0.0, end_s: float | None = None, need_audio: bool = True) -> dict:
    """Decode, resample to fps_out and frame one video into `sink`; -> info dict.
    `check()` is called per frame (it raises to stop, e.g. AngieCancelled).  Only the
    part from start_s to end_s (seconds from its first frame) is kept: output frame 0
    shows the picture on screen at start_s.  need_audio: a video without sound is
    skipped (not when its speech comes from a separate sound file)."""
    import av
    try:
        container = av.open(path, mode="r")
    except Exception as e:  # noqa: BLE001 - any failure means unreadable
        raise Skip(f"unreadable: not a video FFmpeg can open ({type(e).__name__})") from None
    try:
        if not container.streams.video:
            raise Skip("unreadable: no video stream")
        if need_audio and not container.streams.audio:
            raise Skip("no audio track")
        vs = container.streams.video[0]
        vs.thread_type = "AUTO"
        rate = float(vs.average_rate) if vs.average_rate else 0.0
        a_st = container.streams.audio[0] if container.streams.audio else None
        audio_start = (float(a_st.start_time * a_st.time_base)
                       if a_st is not None and a_st.start_time is not None and a_st.time_base else 0.0)
        start_s = max(0.0, float(start_s))
        before = None         # the last frame before start_s: on screen at the part's start
        t0 = None
        prev = None           # (square, time)
        n_out = 0
        n_src = 0
        src_w = src_h = 0
        box = None
        last_dt = 1.0 / rate if rate > 0 else 1.0 / 25
        try:
            for frame in container.decode(vs):
                if check is not None:
                    check()
                t = frame.time
                if t is None:
                    t = n_src / rate if rate > 0 else n_src / 25.0
                if t0 is None:
                    t0 = t
                    src_w, src_h = frame.width, frame.height
                    box = square_box(src_w, src_h, crop)
                t = t - t0 - start_s
                if t < 0:
                    before = frame
                    n_src += 1
                    continue
                if end_s is not None and t >= end_s - start_s:
                    break
                if prev is None and before is not None and t > 0:
                    # the part starts between two frames: the earlier one is on screen
                    prev = (np.ascontiguousarray(cut_square(before.to_ndarray(format="rgb24"), box)), 0.0)
                if prev is not None and t <= prev[1]:
                    continue       # duplicate or out-of-order timestamp: keep the earlier frame
                if prev is not None:
                    # output frames n with n / fps < t are shown by the previous frame
                    n_end = int(math.ceil(t * fps_out - 1e-6))
                    sink.add(prev[0], n_end - n_out)
                    n_out = max(n_out, n_end)
                    last_dt = t - prev[1]
                img = frame.to_ndarray(format="rgb24")
                prev = (np.ascontiguousarray(cut_square(img, box)), t)
                n_src += 1
                if sink.full():
                    break
        except (Skip, AngieCancelled):
            raise
        except Exception as e:  # noqa: BLE001
            if prev is None:
                raise Skip(f"unreadable: the video could not be decoded ({type(e).__name__})") from None
            _log(f"  warning: decoding stopped early ({type(e).__name__}); keeping {n_src} frames")
        if prev is None and before is not None and start_s > 0:
            raise Skip(f"the part from {start_s:.2f} s is past the video's last frame")
        if prev is None:
            raise Skip("unreadable: the video has no frames")
        n_end = int(math.ceil((prev[1] + last_dt) * fps_out - 1e-6))
        if end_s is not None:
            n_end = min(n_end, int(math.ceil((end_s - start_s) * fps_out - 1e-6)))
        sink.add(prev[0], n_end - n_out)
        n_out = max(n_out, n_end)
        sink.flush()
        return {"src_fps": rate, "src_w": src_w, "src_h": src_h, "src_frames": n_src,
                "video_start": float(t0 + start_s), "audio_start": audio_start,
                "n_video": min(n_out, sink.n), "box": list(box)}
    finally:
        container.close()


def _decode_frames(s: Source, size: int, crop, sink: _FrameSink, fps_out: float,
                   frames_fps: float) -> dict:
    from ..images import load_reference, read_picture
    fdir = os.path.join(s.path, "frames")
    names = sorted((f for f in os.listdir(fdir) if f.lower().endswith(IMAGE_EXTS)), key=_natural_key)
    if not names:
        raise Skip("unreadable: frames/ holds no pictures")
    fps_in = frames_fps
    meta_path = os.path.join(s.path, "meta.json")
    if os.path.exists(meta_path):
        try:
            with open(meta_path, encoding="utf-8") as f:
                m = json.load(f)
            if isinstance(m, dict) and float(m.get("fps", 0) or 0) > 0:
                fps_in = float(m["fps"])
        except (OSError, ValueError):
            pass
    # output frame n shows source frame floor(n * fps_in / fps_out)
    n_out = int(math.ceil(len(names) / fps_in * fps_out - 1e-6))
    src_idx = np.floor(np.arange(n_out) * (fps_in / fps_out) + 1e-6).astype(np.int64)
    src_idx = np.minimum(src_idx, len(names) - 1)
    src_w = src_h = 0
    box = None
    j = 0
    while j < n_out and not sink.full():
        i = int(src_idx[j])
        rep = int(np.sum(src_idx[j:] == i))
        path = os.path.join(fdir, names[i])
        try:
            if crop is None:
                t, fr = load_reference(path, size)
                src_w, src_h = fr.src_w, fr.src_h
                box = [fr.crop_x, fr.crop_y, fr.crop_w]
                if sink.pose is not None:     # the same centre square, before resizing
                    sink.pose.add(cut_square(read_picture(path), box), rep)
                sink.flush()
                for _ in range(rep):
                    if sink.full():
                        break
                    sink.f.write(to_uint8(t).tobytes())
                    sink.n += 1
            else:
                img = read_picture(path)
                src_h, src_w = img.shape[:2]
                box = square_box(src_w, src_h, crop)
                sink.add(np.ascontiguousarray(cut_square(img, box)), rep)
        except AngieInputError as e:
            raise Skip(f"unreadable: {e}") from None
        j += rep
    sink.flush()
    return {"src_fps": fps_in, "src_w": src_w, "src_h": src_h, "src_frames": len(names),
            "video_start": 0.0, "audio_start": 0.0, "n_video": sink.n, "box": list(box or []),
            "src_index": src_idx[:sink.n]}


def source_joints(s: Source, info: dict, n: int):
    """The 2D joints of a frame folder's meta.json (`joints_2d`, source pixels per source
    frame, as `synth` writes them) for the n prepared frames, in the prepared square's
    frame normalised to [0, 1] of its side: (n, J, 2) float32 and the joint names, or
    None when the meta has no joints (any other footage) or they do not fit the frames."""
    if s.kind != "frames":
        return None
    path = os.path.join(s.path, "meta.json")
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
        if '"joints_2d"' not in text:
            return None
        m = json.loads(text)
        pts = np.asarray(m["joints_2d"], np.float64)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    idx = np.asarray(info.get("src_index", []), np.int64)[:n]
    box = info.get("box") or []
    if (pts.ndim != 3 or pts.shape[-1] != 2 or len(idx) < n or len(box) != 3
            or pts.shape[0] < info.get("src_frames", 0) or not np.isfinite(pts).all()):
        return None
    x0, y0, side = (float(v) for v in box)
    out = (pts[idx] - np.array([x0, y0])) / side
    names = m.get("joints_2d_names") or [f"joint_{k}" for k in range(pts.shape[1])]
    return out.astype(np.float32), [str(x) for x in names]


JOINTS_UNITS = ("x right, y down, fraction of the prepared square's side from its top left "
                "corner (may lie outside 0..1)")


def _tracked_joints(s: Source, tracker, n: int):
    """((joints, names, visibility) or None, meta fields) of a PoseTracker's video."""
    from .joints2d import POINTS, SOURCE
    seen, found = tracker.frames_seen, tracker.frames_found
    ms = 1000.0 * tracker.seconds / max(seen, 1)
    extra = {"pose_source_frames": seen, "pose_frames_with_person": found,
             "pose_ms_per_frame": round(ms, 1)}
    got = tracker.result(n)
    if got is None:
        _log(f"  warning: {s.vid}: MediaPipe found no person in any of its {seen} frames; "
             "no joints for this video")
        return None, extra
    _log(f"  pose: a person in {found} of {seen} source frames ({ms:.0f} ms a frame)")
    extra.update({"joints_2d_source": SOURCE,
                  "joints_visibility": "joints_visibility.npy: (n_frames, 13) MediaPipe's visibility "
                                       "per joint in 0..1; 0 where no person was found and the "
                                       "joints are carried from the nearest frame with one"})
    return (got[0], list(POINTS), got[1]), extra


def _source_look(s: Source) -> dict:
    """{"look", "look_split"} of a synthetic clip's meta.json (version 3), else {}."""
    if s.kind != "frames":
        return {}
    try:
        with open(os.path.join(s.path, "meta.json"), encoding="utf-8") as f:
            m = json.load(f)
        lk = m.get("look")
        return {"look": str(lk["name"]), "look_split": str(m.get("look_split", ""))} \
            if isinstance(lk, dict) and "name" in lk else {}
    except (OSError, ValueError, TypeError):
        return {}


def prepare_one(s: Source, out_videos: str, cfg: ModelConfig, crop, frames_fps: float,
                min_frames: int, check=None, pose: bool = False) -> dict:
    """Prepare one source into out_videos/<id>; -> its meta dict.  Raises Skip.  `pose`:
    2D joints by MediaPipe (joints2d.py) where the source carries none of its own."""
    import soundfile as sf

    from .. import audio as A
    sig = _signature(s, cfg, crop, frames_fps, pose)
    final = os.path.join(out_videos, s.vid)
    meta_path = os.path.join(final, "meta.json")
    if os.path.exists(meta_path):
        try:
            with open(meta_path, encoding="utf-8") as f:
                old = json.load(f)
            if old.get("signature") == sig and all(
                    os.path.exists(os.path.join(final, n)) for n in
                    ("frames.npy", "mfcc.npy", "onset.npy", "audio.wav")):
                old["reused"] = True
                return old
        except (OSError, ValueError):
            pass
    tmp = os.path.join(out_videos, f".{s.vid}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        # audio first: cheap to check, and a video without sound is useless
        if s.kind == "frames":
            try:
                wave = A.load_audio(s.audio, cfg.audio.sample_rate)
            except AngieInputError as e:
                raise Skip(f"unreadable audio: {e}") from None
        tracker = None
        if _runs_pose(s, pose):
            from .joints2d import PoseTracker
            tracker = PoseTracker()     # one per video: its tracking must not cross videos
        sink = _FrameSink(tmp, cfg.image_size, pose=tracker)
        try:
            if s.kind == "video":
                info = _decode_video(s.path, cfg.image_size, crop, sink, NATIVE_FPS, check,
                                     s.start_s, s.end_s, need_audio=not s.sound)
                try:
                    wave = A.load_audio(s.sound or s.path, cfg.audio.sample_rate)
                except AngieInputError as e:
                    msg = str(e)
                    raise Skip("no audio track" if "no audio stream" in msg else
                               f"unreadable audio: {msg}") from None
                # seconds of audio before frame 0: the sound file's own second, or the
                # file's audio aligned by the streams' start times
                off = (s.sound_start_s if s.sound else info["video_start"] - info["audio_start"])
                k = int(round(off * cfg.audio.sample_rate))
                if k > 0:
                    wave = wave[k:]
                elif k < 0:
                    wave = np.concatenate([np.zeros(-k, np.float32), wave])
            else:
                info = _decode_frames(s, cfg.image_size, crop, sink, NATIVE_FPS, frames_fps)
            dur = len(wave) / float(cfg.audio.sample_rate)
            n_audio = A.n_video_frames(dur, NATIVE_FPS) if len(wave) else 0
            n = min(info["n_video"], n_audio)
            if n < min_frames:
                raise Skip(f"too short ({n} frames at {NATIVE_FPS} fps < {min_frames}, "
                           f"{n / NATIVE_FPS:.1f} s)")
            sink.finish(n, os.path.join(tmp, "frames.npy"))
        finally:
            if not sink.f.closed:
                sink.f.close()
            if tracker is not None:
                tracker.close()
        wave = wave[:int(math.ceil(n / NATIVE_FPS * cfg.audio.sample_rate))]
        mf, on = A.features_for(wave, n, cfg)
        np.save(os.path.join(tmp, "mfcc.npy"), mf.astype(np.float32))
        np.save(os.path.join(tmp, "onset.npy"), on.astype(np.float32))
        sf.write(os.path.join(tmp, "audio.wav"), wave, cfg.audio.sample_rate, subtype="FLOAT")
        joints = source_joints(s, info, n)
        extra = {}
        if tracker is not None:
            joints, extra = _tracked_joints(s, tracker, n)
            if joints is not None:
                np.save(os.path.join(tmp, "joints_visibility.npy"), joints[2])
        if joints is not None:
            np.save(os.path.join(tmp, "joints.npy"), joints[0])
            extra.update({"joints_2d_names": joints[1], "joints_2d_units": JOINTS_UNITS})
        look = _source_look(s)
        if look:
            extra.update(look)
        meta = {"id": s.vid, "speaker": s.speaker, "kind": s.kind,
                "source": s.path, "audio_source": s.audio or s.sound or s.path, **s.span(),
                "fps": NATIVE_FPS, "n_frames": int(n), "image_size": cfg.image_size,
                "duration_s": n / NATIVE_FPS, "crop": list(crop) if crop else None,
                "framing": "centre square" if crop is None else "crop", "signature": sig,
                **{k: v for k, v in info.items() if k not in ("n_video", "src_index")},
                **extra}
        with open(os.path.join(tmp, "meta.json"), "w", encoding="utf-8") as f:
            json.dump(meta, f, indent=1)
        if os.path.exists(final):
            shutil.rmtree(final)
        os.replace(tmp, final)
        return meta
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _atomic_json(path: str, obj) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=1)
    os.replace(tmp, path)


def prepare(src: str | None, out: str, cfg: ModelConfig, crop=None, seed: int = 0,
            frames_fps: float = 25.0, progress=True, test_fraction: float = TEST_FRACTION,
            sources: list[Source] | None = None, check=None, on_source=None,
            pose: bool = False) -> dict:
    """Prepare every source under `src` (or the given `sources`) into `out`; -> the index
    dict.  `check()` is called between sources and per decoded frame (it raises to stop);
    `on_source(i, n, rel, meta or None, reason or None)` after each source.  `pose`: 2D
    joints of every source without its own by MediaPipe (joints2d.py); refused at once
    when MediaPipe cannot be imported."""
    log = _log if progress else (lambda m: None)
    if pose:
        from .joints2d import require
        require()
    if sources is None:
        sources, skipped = find_sources(src)
    else:
        skipped = []
    if not sources and not skipped:
        raise AngieInputError(f"--src '{src}' holds no videos ({', '.join(VIDEO_EXTS)}) and no "
                              "frame folders (a folder with frames/ and an audio file)")
    out_videos = os.path.join(out, "videos")
    os.makedirs(out_videos, exist_ok=True)
    T = cfg.clip_frames
    videos = []
    t_start = time.monotonic()
    for i, s in enumerate(sources):
        t0 = time.monotonic()
        rel = os.path.relpath(s.path, os.path.abspath(src)) if src else s.path
        if check is not None:
            check()
        try:
            meta = prepare_one(s, out_videos, cfg, crop, frames_fps, T, check, pose)
        except Skip as e:
            skipped.append({"source": rel, "reason": str(e)})
            log(f"[{i + 1}/{len(sources)}] {rel}: skipped: {e}")
            if on_source is not None:
                on_source(i, len(sources), rel, None, str(e))
            continue
        if on_source is not None:
            on_source(i, len(sources), rel, meta, None)
        videos.append({"id": meta["id"], "speaker": meta["speaker"], "n_frames": meta["n_frames"],
                       "source": rel,
                       **({"joints": True} if meta.get("joints_2d_names") else {}),
                       **({k: meta[k] for k in ("look", "look_split") if meta.get(k)})})
        dt = time.monotonic() - t0
        el = time.monotonic() - t_start
        eta = el / (i + 1) * (len(sources) - i - 1)
        log(f"[{i + 1}/{len(sources)}] {rel}: {meta['n_frames']} frames "
            f"({meta['duration_s']:.1f} s){' (reused)' if meta.get('reused') else ''} "
            f"in {dt:.1f} s, ETA {eta:.0f} s")
    # drop stale video folders of sources that are gone
    keep = {v["id"] for v in videos}
    for name in os.listdir(out_videos):
        if name not in keep:
            shutil.rmtree(os.path.join(out_videos, name), ignore_errors=True)
    split = split_videos(videos, seed, test_fraction)
    for v in videos:
        v["split"] = split[v["id"]]
        v["n_clips"] = n_clips(v["n_frames"], T, cfg.clip_stride)
    videos.sort(key=lambda v: v["id"])
    index = {"format": INDEX_FORMAT, "version": INDEX_VERSION, "fps": NATIVE_FPS,
             "image_size": cfg.image_size, "clip_frames": T, "clip_stride": cfg.clip_stride,
             "audio": cfg.audio.feature_dict(), "onset_dim": cfg.audio.onset_dim,
             "config": cfg.name, "seed": int(seed), "test_fraction": float(test_fraction),
             "crop": list(crop) if crop else None, "src": os.path.abspath(src) if src else None,
             "videos": videos, "skipped": skipped}
    _atomic_json(os.path.join(out, "index.json"), index)
    n_tr = sum(v["split"] == "train" for v in videos)
    n_te = len(videos) - n_tr
    c_tr = sum(v["n_clips"] for v in videos if v["split"] == "train")
    c_te = sum(v["n_clips"] for v in videos if v["split"] == "test")
    log(f"summary: {len(videos)} videos usable ({n_tr} train / {n_te} test; clips of {T} frames "
        f"every {cfg.clip_stride}: {c_tr} train / {c_te} test), {len(skipped)} skipped")
    reasons: dict[str, int] = {}
    for s in skipped:
        key = s["reason"].split(" (")[0].split(":")[0]
        reasons[key] = reasons.get(key, 0) + 1
        log(f"  skipped {s['source']}: {s['reason']}")
    if reasons:
        log("  skipped by reason: " + ", ".join(f"{k}: {v}" for k, v in sorted(reasons.items())))
    if not videos:
        where = src or ", ".join(s.path for s in sources)
        raise AngieInputError(f"no usable video in '{where}' ({len(skipped)} skipped: "
                              + "; ".join(f"{k} x{v}" for k, v in sorted(reasons.items()))
                              + f"); each needs an audio track and at least {T} frames "
                              f"({T / NATIVE_FPS:.1f} s)")
    return index


# ----------------------------------------------------------------------------- loading

def load_index(data_dir: str) -> dict:
    path = os.path.join(data_dir, "index.json")
    try:
        with open(path, encoding="utf-8") as f:
            idx = json.load(f)
    except FileNotFoundError:
        raise AngieInputError(f"--data '{data_dir}' has no index.json; prepare it first with "
                              "`python -m core prepare --src VIDEOS --out DATA`") from None
    except (OSError, ValueError) as e:
        raise AngieInputError(f"'{path}' is not readable ({e}); prepare the data again") from None
    if idx.get("format") != INDEX_FORMAT:
        raise AngieInputError(f"'{path}' is not an ANGIE dataset index; prepare the data again")
    return idx


def parse_video_weights(specs) -> tuple:
    """`--video-weight PATTERN=W` values -> ((pattern, w), ...), W a number above 0."""
    out = []
    for spec in specs or ():
        pattern, eq, w = str(spec).rpartition("=")
        try:
            weight = float(w)
        except ValueError:
            weight = float("nan")
        if not eq or not pattern or not (weight > 0 and math.isfinite(weight)):
            raise AngieInputError(f"--video-weight '{spec}': give PATTERN=WEIGHT, a video id, "
                                  "speaker or look (wildcards allowed) and a weight above 0, "
                                  "e.g. --video-weight 'olive_navy_dots=3'")
        out.append((pattern, weight))
    return tuple(out)


def frames_to_tensor(frames, device=None):
    """uint8 (..., S, S, 3) numpy -> float32 torch (N, 3, S, S) in [0, 1]."""
    import torch
    a = np.ascontiguousarray(frames)
    if not a.flags.writeable:          # a read-only memory map: torch wants its own copy
        a = a.copy()
    t = torch.from_numpy(a).to(device=device)
    t = t.reshape(-1, *a.shape[-3:]).permute(0, 3, 1, 2).to(torch.float32) / 255.0
    return t


@dataclass
class Clip:
    frames: np.ndarray      # uint8 (T, S, S, 3)
    mfcc: np.ndarray        # float32 (T, 28, 12)
    onset: np.ndarray       # float32 (T, D)
    video: str
    speaker: str
    start: int


class ClipDataset:
    """Clips of a prepared dataset: `ds[i]` -> Clip.  split 'train', 'test' or 'all'.

    The arrays are memory-mapped; a clip is a view until it is copied.  `clips` lists
    (video index, start frame); `videos` the index entries of the split."""

    def __init__(self, data_dir: str, split: str = "train", cfg: ModelConfig | None = None):
        if split not in ("train", "test", "all"):
            raise AngieInputError(f"split '{split}' is not one of train, test, all")
        self.data_dir = data_dir
        self.index = load_index(data_dir)
        self.cfg = cfg
        size = self.index["image_size"]
        if cfg is not None:
            if cfg.image_size != size:
                raise AngieInputError(f"dataset '{data_dir}' was prepared at {size} x {size}; the "
                                      f"config '{cfg.name}' needs {cfg.image_size}: prepare it again "
                                      f"with --config {cfg.name}")
            if cfg.audio.feature_dict() != self.index.get("audio"):
                raise AngieInputError(f"dataset '{data_dir}' was prepared with other audio "
                                      f"features than config '{cfg.name}'; prepare it again")
            self.T, self.stride = cfg.clip_frames, cfg.clip_stride
        else:
            self.T, self.stride = self.index["clip_frames"], self.index["clip_stride"]
        self.image_size = size
        self.split = split
        self.videos = [v for v in self.index["videos"] if split == "all" or v["split"] == split]
        self.clips = [(vi, s) for vi, v in enumerate(self.videos)
                      for s in clip_starts(v["n_frames"], self.T, self.stride)]
        self._arrays: dict[int, tuple] = {}
        self.clip_p = None           # frame_pairs' clip probabilities (weigh_videos); None: uniform

    def weigh_videos(self, weights) -> dict:
        """Draw the clips of some videos more (or less) often in frame_pairs: `weights` is
        ((pattern, w), ...) from parse_video_weights; a video matches a pattern (fnmatch)
        by its id, its speaker or its look, and the weights of every pattern it matches
        multiply.  -> {video id: weight} of the videos whose weight is not 1."""
        if not weights:
            self.clip_p = None
            return {}
        w_video = np.ones(len(self.videos))
        for pattern, w in weights:
            hit = [vi for vi, v in enumerate(self.videos)
                   if any(fnmatch.fnmatchcase(str(v.get(k, "")), pattern) for k in ("id", "speaker", "look"))]
            if not hit:
                names = sorted({str(v.get(k)) for v in self.videos for k in ("speaker", "look") if v.get(k)})
                raise AngieInputError(
                    f"--video-weight '{pattern}={w:g}': no {self.split} video of '{self.data_dir}' has "
                    f"an id, speaker or look matching '{pattern}'; speakers and looks there: "
                    f"{', '.join(names[:12]) or '(none named)'}")
            w_video[hit] *= w
        p = np.array([w_video[vi] for vi, _ in self.clips], np.float64)
        self.clip_p = p / p.sum()
        return {self.videos[vi]["id"]: float(w_video[vi]) for vi in range(len(self.videos))
                if w_video[vi] != 1.0}

    def __len__(self) -> int:
        return len(self.clips)

    def video_dir(self, vi: int) -> str:
        return os.path.join(self.data_dir, "videos", self.videos[vi]["id"])

    def arrays(self, vi: int):
        """(frames, mfcc, onset) memory maps of video vi."""
        a = self._arrays.get(vi)
        if a is None:
            d = self.video_dir(vi)
            try:
                a = tuple(np.load(os.path.join(d, n), mmap_mode="r")
                          for n in ("frames.npy", "mfcc.npy", "onset.npy"))
            except (OSError, ValueError) as e:
                raise AngieInputError(f"dataset video '{d}' is damaged or missing ({e}); "
                                      "prepare the data again") from None
            self._arrays[vi] = a
        return a

    def joints(self, vi: int):
        """The 2D joints (n_frames, J, 2) float32 of video vi (fraction of the side; from a
        synthetic clip's meta.json, or MediaPipe's with `prepare --pose`), or None where
        the footage has none."""
        if not self.videos[vi].get("joints"):
            return None
        path = os.path.join(self.video_dir(vi), "joints.npy")
        try:
            return np.load(path, mmap_mode="r")
        except (OSError, ValueError) as e:
            raise AngieInputError(f"dataset video '{path}' is damaged or missing ({e}); "
                                  "prepare the data again") from None

    def joint_names(self, vi: int):
        try:
            with open(os.path.join(self.video_dir(vi), "meta.json"), encoding="utf-8") as f:
                return json.load(f).get("joints_2d_names")
        except (OSError, ValueError):
            return None

    def __getitem__(self, i: int) -> Clip:
        vi, s = self.clips[i]
        fr, mf, on = self.arrays(vi)
        sl = slice(s, s + self.T)
        v = self.videos[vi]
        return Clip(fr[sl], mf[sl], on[sl], v["id"], v["speaker"], s)

    def clip_ids(self) -> list[tuple[str, int]]:
        return [(self.videos[vi]["id"], s) for vi, s in self.clips]

    def frame_pairs(self, rng: np.random.Generator, n: int, with_joints: bool = False):
        """n (source, driving) uint8 frame pairs, each from one random clip (uniform over
        clips, or as weigh_videos set, then two frames uniform within it) -> two arrays (n, S, S, 3); with
        `with_joints` also their 2D joints, two arrays (n, J, 2) (the same draws of rng)."""
        if not self.clips:
            raise AngieInputError(f"dataset '{self.data_dir}' has no {self.split} clips")
        if self.clip_p is None:
            ci = rng.integers(0, len(self.clips), size=n)
        else:
            ci = rng.choice(len(self.clips), size=n, p=self.clip_p)
        fi = rng.integers(0, self.T, size=(n, 2))
        src, drv, jsrc, jdrv = [], [], [], []
        for c, (a, b) in zip(ci, fi):
            vi, s = self.clips[int(c)]
            fr = self.arrays(vi)[0]
            src.append(np.asarray(fr[s + int(a)]))
            drv.append(np.asarray(fr[s + int(b)]))
            if with_joints:
                j = self.joints(vi)
                if j is None:
                    raise AngieInputError(f"dataset video '{self.video_dir(vi)}' has no 2D joints "
                                          "(joints.npy), which the part prior needs; train "
                                          "without --part-prior")
                jsrc.append(np.asarray(j[s + int(a)]))
                jdrv.append(np.asarray(j[s + int(b)]))
        if with_joints:
            return np.stack(src), np.stack(drv), np.stack(jsrc), np.stack(jdrv)
        return np.stack(src), np.stack(drv)


def pool_onset(onset: np.ndarray, frames_per_code: int) -> np.ndarray:
    from ..audio import pool_to_codes
    return pool_to_codes(onset, frames_per_code)


# ----------------------------------------------------------------------------- command line

def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m core prepare",
                                description="Prepare a dataset of talking-speaker videos "
                                            "(see core/training/data.py for the rules).")
    p.add_argument("--src", required=True, help="folder of videos and/or frame folders")
    p.add_argument("--out", required=True, help="dataset folder to write (DATA)")
    p.add_argument("--config", default="tiny", help="preset (tiny, small, paper) or config JSON; "
                   "sets the resolution, audio features and clip length (default tiny)")
    p.add_argument("--fps", type=float, default=25.0, help="model frame rate; must be 25 (native)")
    p.add_argument("--crop", default=None, help="x,y,w,h in source pixels: frame the square "
                   "of side max(w, h) centred on this rectangle (default: centre square)")
    p.add_argument("--seed", type=int, default=0, help="seed of the train/test split (default 0)")
    p.add_argument("--test-fraction", type=float, default=TEST_FRACTION,
                   help="share of the videos held out as the test split (default 0.1)")
    p.add_argument("--frames-fps", type=float, default=25.0,
                   help="rate of frame folders without a meta.json fps (default 25)")
    p.add_argument("--pose", action="store_true",
                   help="2D joints (joints.npy) of every video by MediaPipe Pose, for train "
                        "--part-prior and the joint metrics; needs mediapipe 0.10.21 (`make env` "
                        "builds .venv-pose); frame folders with joints_2d keep their own")
    a = p.parse_args(argv)
    if a.pose:                          # before any work: a missing MediaPipe is one line
        from .joints2d import require
        require()
    if abs(a.fps - NATIVE_FPS) > 1e-9:
        raise AngieInputError(f"--fps {a.fps}: the model's native rate is {NATIVE_FPS} fps; "
                              "sources of any rate are resampled to it")
    if not a.frames_fps > 0:
        raise AngieInputError("--frames-fps must be positive")
    if not 0.0 <= a.test_fraction < 1.0:
        raise AngieInputError("--test-fraction must be in [0, 1)")
    cfg = load_config(a.config)
    crop = parse_crop(a.crop)
    t0 = time.monotonic()
    idx = prepare(a.src, a.out, cfg, crop=crop, seed=a.seed, frames_fps=a.frames_fps,
                  test_fraction=a.test_fraction, pose=a.pose)
    _log(f"wrote {os.path.join(a.out, 'index.json')} ({len(idx['videos'])} videos) in "
         f"{time.monotonic() - t0:.1f} s")
    return 0
