"""regions.json: the one writer (frame by frame, so memory does not grow with the audio)
and the one reader of the motion a job wrote (docs/ARCHITECTURE.md has the format).

Standard library only at import time: the add-on reads these files inside Blender.
"""
from __future__ import annotations

import json
import os

from .errors import AngieInputError, os_error_message

FORMAT = "angie-regions"
VERSION = 1
_HEAD_BYTES = 1 << 16     # the header precedes the frames and is far smaller


class RegionsFile:
    """regions.json, written frame by frame (memory does not grow with the audio).
    An OSError (disk full, ...) becomes the writer's one-line AngieInputError."""

    def __init__(self, path, fps, n_frames, width, height, num_regions, extra: dict | None = None):
        import numpy      # here, not at import time: Blender reads these files
        self._round = numpy.round
        self.path = os.fspath(path)
        self.f = self._io(open, self.path, "w", encoding="utf-8")
        head = {"format": FORMAT, "version": VERSION, "fps": fps, "n_frames": n_frames,
                "width": width, "height": height, "num_regions": num_regions,
                "coordinates": "pixels; origin top-left corner; x right, y down; "
                               "pixel (c, r) covers [c, c+1) x [r, r+1)"}
        head.update(extra or {})    # a motion file's provenance and exact-value note (core/motion_file.py)
        self._io(self.f.write, json.dumps(head)[:-1] + ', "frames": [\n')
        self.n = 0

    def _io(self, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except OSError as e:
            raise AngieInputError(os_error_message(e, "regions.json", os.path.dirname(self.path))) from None

    def add(self, mu_px, cov_px, exact: str | None = None) -> None:
        """One frame: mu_px (K, 2) and cov_px (K, 2, 2) numpy arrays in pixels; `exact`
        the frame's lossless network values (motion_file.encode_exact), if any."""
        rec = {"mu": self._round(mu_px, 4).tolist(), "cov": self._round(cov_px, 4).tolist()}
        if exact is not None:
            rec["z"] = exact
        self._io(self.f.write, ("" if self.n == 0 else ",\n") + json.dumps(rec))
        self.n += 1

    def close(self) -> None:
        self._io(self.f.write, "\n]}\n")
        self._io(self.f.close)

    def discard(self) -> None:
        """Close without finishing the file (the job failed; its folder is deleted)."""
        if not self.f.closed:
            try:
                self.f.close()
            except OSError:     # the flush of a full disk; the first error is the one reported
                pass


def _bad(path: str, why: str) -> AngieInputError:
    return AngieInputError(f"regions file '{path}' {why}; run the job again to rewrite it")


def _check_head(path: str, data) -> dict:
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise _bad(path, "is not an ANGIE regions file")
    if int(data.get("version", 0)) > VERSION:
        raise AngieInputError(f"regions file '{path}' was written by a newer version of the add-on "
                              f"(version {data.get('version')}); update the add-on")
    try:
        for key in ("width", "height", "num_regions", "n_frames"):
            data[key] = int(data[key])
        data["fps"] = float(data["fps"])
    except (KeyError, TypeError, ValueError):
        raise _bad(path, "has a damaged header") from None
    return data


def _load(path, parse) -> dict:
    """parse(text file) -> dict, with every way of failing as one line."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            data = parse(f)
    except OSError as e:
        raise _bad(path, f"cannot be read ({e.strerror or e})") from None
    except UnicodeDecodeError:
        raise _bad(path, "is not text") from None
    except ValueError:
        raise _bad(path, "is not complete JSON") from None
    return _check_head(path, data)


def _parse_head(f):
    head = f.read(_HEAD_BYTES)
    i = head.find('"frames"')
    return json.loads(head[:i].rstrip().rstrip(",") + "}") if i > 0 else json.loads(head)


def read_header(path) -> dict:
    """The header fields of a regions file (fps, n_frames, width, height, num_regions)
    without parsing its frames."""
    return _load(path, _parse_head)


def read_regions(path) -> dict:
    """The whole regions file: the header fields and `frames`, a list of
    {"mu": [[x, y]] * K, "cov": [[[cxx, cxy], [cxy, cyy]]] * K} in pixels."""
    data = _load(path, json.load)
    if not isinstance(data.get("frames"), list):
        raise _bad(os.fspath(path), "has no frames")
    return data
