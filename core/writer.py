"""The one writer of image sequences, and the atomic job folder.

Details: docs/ARCHITECTURE.md, "core/writer.py".
"""
from __future__ import annotations

import errno
import os
import queue
import secrets
import shutil
import sys
import threading
import time

import numpy as np

from .errors import AngieInputError, errno_from_text
from .errors import os_error_message as _os_error_message
from .images import srgb_to_linear

MARKER = ".angie-output"
#: zlib compression level of PNG frames (0-9) and the libpng row filter (0x20: "up");
#: see the module docstring
PNG_LEVEL = 1
PNG_FILTER = 0x20
FORMATS = ("exr", "png")


# --------------------------------------------------------------------------- frames
class SequenceWriter:
    """Numbered frames in one folder.  `write(number, image)` writes the file whose
    name carries that frame number: `write(1, img)` -> `frame_000001.png`.  `start`
    (default 1, as the output folder's frames are numbered from 1) is the lowest number
    accepted and the number `write_next` begins with."""

    def __init__(self, folder, fmt: str = "png", prefix: str = "frame_", start: int = 1,
                 digits: int = 6, metadata: dict | None = None, watermark=None):
        fmt = str(fmt).lower().lstrip(".")
        if fmt not in FORMATS:
            raise AngieInputError(f"unknown frame format '{fmt}'; choose exr or png")
        self.folder = os.path.abspath(os.fspath(folder))
        self.fmt = fmt
        self.prefix = prefix
        self.start = int(start)
        self.digits = int(digits)
        self.written: list[str] = []
        self._next = self.start
        self._lock = threading.Lock()      # FrameWriter's workers write frames at once
        self.metadata = metadata
        self.watermark = watermark
        self._png_chunks = b""
        if metadata and fmt == "png":
            from .provenance import png_chunks
            self._png_chunks = png_chunks(metadata)
        try:
            os.makedirs(self.folder, exist_ok=True)
        except OSError as e:
            raise AngieInputError(_os_error_message(e, "the frames folder", self.folder)) from None

    def name_for(self, number: int) -> str:
        number = int(number)
        if number < self.start:
            raise ValueError(f"frame number {number} is below the first number {self.start}")
        return f"{self.prefix}{number:0{self.digits}d}.{self.fmt}"

    def path_for(self, number: int) -> str:
        return os.path.join(self.folder, self.name_for(number))

    # the encoding of one frame ---------------------------------------------------
    def encode(self, image) -> np.ndarray:
        """Display-referred float image -> the array stored in the file (uint8 sRGB for
        PNG; float32 linear, premultiplied when RGBA, for EXR, cast to half on write)."""
        a = np.asarray(image)
        if a.ndim == 2:
            a = a[:, :, None].repeat(3, axis=2)
        if a.ndim != 3 or a.shape[2] not in (3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
            raise ValueError(f"frame must be (H, W, 3) or (H, W, 4), got {a.shape}")
        a = np.nan_to_num(a.astype(np.float32, copy=False), nan=0.0, posinf=1.0, neginf=0.0)
        a = np.clip(a, 0.0, 1.0)
        if self.fmt == "png":
            return np.ascontiguousarray(np.rint(a * 255.0).astype(np.uint8))
        out = np.empty(a.shape, np.float32)  # C-contiguous, whatever the layout of `image`
        out[..., :3] = srgb_to_linear(a[..., :3])
        if a.shape[2] == 4:
            out[..., 3] = a[..., 3]
            out[..., :3] *= a[..., 3:4]
        return out

    def write_next(self, image) -> str:
        """Write the next frame: `start`, then one more than the last written number."""
        return self.write(self._next, image)

    def write(self, number: int, image) -> str:
        """Write frame `number` (the number in the file name); returns its path."""
        final = self.path_for(number)
        if self.watermark is not None:
            image = self.watermark.apply(image)
        data = self.encode(image)
        tmp = os.path.join(self.folder, f".{os.path.basename(final)}.tmp-{os.getpid()}")
        try:
            self._write_file(tmp, data)
            os.replace(tmp, final)
        except OSError as e:
            _silent_remove(tmp)
            raise AngieInputError(_os_error_message(e, f"frame '{os.path.basename(final)}'",
                                                    self.folder)) from None
        except BaseException:
            _silent_remove(tmp)
            raise
        with self._lock:
            self.written.append(final)
            self._next = max(self._next, int(number) + 1)
        return final

    def _write_file(self, path: str, array: np.ndarray) -> None:
        """Write one encoded frame to `path` with OpenImageIO.  Raises OSError on any
        failure (tests replace this method to simulate a full disk)."""
        attrs = ()
        if self.fmt == "exr" and self.metadata:
            from .provenance import attributes
            attrs = attributes(self.metadata)
        write_encoded(path, array, self.fmt, attrs)
        if self._png_chunks:
            # OpenImageIO writes string attributes to PNG as Latin-1 tEXt and no XMP
            from .provenance import insert_png_chunks
            insert_png_chunks(path, self._png_chunks)


def write_encoded(path: str, array: np.ndarray, fmt: str, attributes=()) -> None:
    """One encoded image (uint8 for PNG, float for EXR half) to `path` with OpenImageIO,
    with the sequence writer's settings.  Raises OSError on any failure."""
    import OpenImageIO as oiio
    # Python creates the file first: permission / read-only / no-inode errors arrive
    # as real OSErrors with errno; OpenImageIO then writes into it.
    with open(path, "wb"):
        pass
    h, w, c = array.shape
    if fmt == "png":
        spec = oiio.ImageSpec(w, h, c, "uint8")
        spec.attribute("oiio:ColorSpace", "sRGB")
        spec.attribute("png:compressionLevel", PNG_LEVEL)
        spec.attribute("png:filter", PNG_FILTER)
        if c == 4:
            spec.attribute("oiio:UnassociatedAlpha", 1)   # data is straight: keep it
    else:
        spec = oiio.ImageSpec(w, h, c, "half")
        spec.attribute("compression", "zip")
        spec.attribute("oiio:ColorSpace", "lin_rec709")
        # OpenImageIO stamps EXR headers with the current time unless DateTime is
        # set; empty leaves it out, so the same frame gives the same bytes
        spec.attribute("DateTime", "")
    for key, text in attributes:
        spec.attribute(key, text)
    spec.channelnames = ("R", "G", "B", "A")[:c]
    spec.alpha_channel = 3 if c == 4 else -1
    out = oiio.ImageOutput.create(fmt)
    if out is None:
        raise OSError(errno.EIO, f"OpenImageIO has no {fmt} writer: {oiio.geterror()}")
    ok = out.open(path, spec)
    if ok:
        ok = out.write_image(array)
        ok = out.close() and ok
    if not ok:
        err = out.geterror() or oiio.geterror() or "write failed"
        code = errno_from_text(err)
        if code == errno.EIO:
            try:
                if shutil.disk_usage(os.path.dirname(os.path.abspath(path))).free < array.nbytes + (1 << 20):
                    code = errno.ENOSPC
            except OSError:
                pass
        raise OSError(code, " ".join(err.split()) or os.strerror(code))


def write_png(path, img: np.ndarray) -> str:
    """A single 8-bit RGB(A) picture (uint8 (H, W, 3|4)) as PNG, e.g. a still or a contact
    sheet; frames of a job go through SequenceWriter."""
    write_encoded(os.fspath(path), np.ascontiguousarray(img, np.uint8), "png")
    return os.fspath(path)


def _silent_remove(path: str) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


# --------------------------------------------------------------------------- job folder
def _pid_alive(pid: int) -> bool:
    if pid <= 0:
        return False
    if pid == os.getpid():
        return True
    if sys.platform == "win32":  # os.kill(pid, 0) would terminate the process there
        import ctypes
        kernel32 = ctypes.windll.kernel32
        handle = kernel32.OpenProcess(0x1000, False, pid)  # PROCESS_QUERY_LIMITED_INFORMATION
        if not handle:
            return ctypes.get_last_error() == 5  # access denied: it exists
        try:
            code = ctypes.c_ulong()
            if kernel32.GetExitCodeProcess(handle, ctypes.byref(code)):
                return code.value == 259  # STILL_ACTIVE
            return True
        finally:
            kernel32.CloseHandle(handle)
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    except OSError:
        return False
    return True


def _stale_siblings(final_dir: str):
    final_dir = os.path.abspath(os.fspath(final_dir)).rstrip(os.sep) or os.sep
    parent, base = os.path.split(final_dir)
    try:
        names = os.listdir(parent)
    except OSError:
        return
    for name in names:
        for tag in (".partial-", ".old-"):
            head = base + tag
            if name.startswith(head):
                pid_s = name[len(head):].split("-", 1)[0]
                if pid_s.isdigit():
                    yield os.path.join(parent, name), int(pid_s)


def cleanup_stale(final_dir) -> list[str]:
    """Remove `<final>.partial-<pid>-*` and `<final>.old-<pid>-*` siblings whose process
    is no longer running (killed runs).  Returns the removed paths."""
    removed = []
    for path, pid in _stale_siblings(final_dir):
        if _pid_alive(pid):
            continue
        if os.path.isdir(path) and not os.path.islink(path):
            shutil.rmtree(path, ignore_errors=True)
        else:
            _silent_remove(path)
        if not os.path.lexists(path):
            removed.append(path)
    return removed


def _replaceable(path: str) -> bool:
    """An existing final folder may be replaced if it is empty or was written by us."""
    try:
        return os.path.isfile(os.path.join(path, MARKER)) or not os.listdir(path)
    except OSError:
        return False


class OutputLock:
    """`<final>.lock`: at most one job writes an output folder.

    POSIX: `fcntl.flock` on the file, which the kernel releases when the holder dies
    (kill -9 included), so a lock left by a dead process is simply taken over; the file
    holds the holder's pid for the refusal message.  Without flock (Windows): the file
    is created exclusively and one naming a dead process is taken over."""

    def __init__(self, final: str):
        self.final = final
        self.path = final + ".lock"
        self.fd: int | None = None

    def _refuse(self, pid: str) -> AngieInputError:
        who = f"process {pid}" if pid else "another process"
        return AngieInputError(f"output folder '{self.final}' is in use by another ANGIE job "
                               f"({who}); wait for it to finish or cancel it, or choose another "
                               "output folder")

    def _holder(self, fd: int) -> str:
        for _ in range(20):                    # the holder writes its pid right after locking
            os.lseek(fd, 0, os.SEEK_SET)
            text = os.read(fd, 64).decode("ascii", "replace").strip()
            if text:
                return text.split()[0]
            time.sleep(0.01)
        return ""

    def acquire(self) -> None:
        try:
            import fcntl
        except ImportError:
            fcntl = None
        try:
            if fcntl is None:
                self._acquire_exclusive()
            else:
                self._acquire_flock(fcntl)
        except OSError as e:
            raise AngieInputError(_os_error_message(e, "the lock file", os.path.dirname(self.path))) from None

    def _acquire_flock(self, fcntl) -> None:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                if e.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK):
                    os.close(fd)               # no flock on this file system: go unlocked
                    return
                pid = self._holder(fd)
                os.close(fd)
                raise self._refuse(pid) from None
            # the previous holder unlinks the file before unlocking: the file we locked
            # may no longer be the one at the path
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd = fd
            return

    def _acquire_exclusive(self) -> None:
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                try:
                    with open(self.path, encoding="ascii", errors="replace") as f:
                        pid = f.read().strip()
                except OSError:
                    pid = ""
                if pid.isdigit() and _pid_alive(int(pid)):
                    raise self._refuse(pid) from None
                _silent_remove(self.path)      # left by a dead process: take it over
                continue
            os.write(fd, f"{os.getpid()}\n".encode())
            self.fd = fd
            return
        raise self._refuse("")

    def release(self) -> None:
        if self.fd is None:
            return
        _silent_remove(self.path)              # before unlocking (see _acquire_flock)
        try:
            os.close(self.fd)
        except OSError:
            pass
        self.fd = None


class OutputDir:
    """Atomic job folder.

        with OutputDir(final) as out:
            SequenceWriter(os.path.join(out.path, "frames"), "exr").write(1, img)
            ...
            out.commit()       # swap in; without it, nothing of this run remains

    `path` is the partial folder while working and the final folder after commit().
    `force=True` allows replacing an existing non-empty folder that OutputDir did not
    write (default: refused in __enter__, before any work is done).  The folder's
    `OutputLock` is held from __enter__ to __exit__.  With `resume_key` the partial
    folder is `<final>.partial-resume-<key>`: kept on failure, adopted when it exists
    (`resumed`), and other keys' resume folders are removed (one resumable job per
    output folder)."""

    def __init__(self, final_dir, force: bool = False, resume_key: str | None = None):
        self.final = os.path.abspath(os.fspath(final_dir)).rstrip(os.sep) or os.sep
        self.force = bool(force)
        self.resume_key = resume_key
        self.resumed = False
        self.partial: str | None = None
        self.committed = False
        self.lock = OutputLock(self.final)
        # commit, abort and abandon (another thread, right before the process exits)
        # never interleave: a forced exit never sees a half-swapped folder
        self._swap = threading.RLock()

    @property
    def path(self) -> str:
        if self.committed:
            return self.final
        if self.partial is None:
            raise RuntimeError("OutputDir is used outside its with block")
        return self.partial

    def _check_final(self) -> None:
        f = self.final
        if os.path.lexists(f) and not os.path.isdir(f):
            raise AngieInputError(f"output path '{f}' is an existing file, not a folder; "
                                  "choose a folder path")
        if os.path.isdir(f) and not self.force and not _replaceable(f):
            raise AngieInputError(f"output folder '{f}' already exists and was not written by "
                                  "ANGIE; choose a new or empty folder (its content would be "
                                  "replaced)")

    def __enter__(self) -> "OutputDir":
        parent = os.path.dirname(self.final)
        try:
            os.makedirs(parent, exist_ok=True)
        except OSError as e:
            raise AngieInputError(_os_error_message(e, "the output folder", parent)) from None
        if not os.path.isdir(parent):
            raise AngieInputError(f"cannot create output folder in '{parent}': it is not a "
                                  "folder; choose another output folder")
        self._check_final()
        self.lock.acquire()
        try:
            cleanup_stale(self.final)
            self.partial = self._make_partial(parent)
        except BaseException:
            self.lock.release()
            raise
        self.committed = False
        return self

    def _make_partial(self, parent: str) -> str:
        if self.resume_key is not None:
            partial = f"{self.final}.partial-resume-{self.resume_key}"
            for other in resume_folders(self.final):
                if other != partial:
                    shutil.rmtree(other, ignore_errors=True)
            if os.path.isdir(partial) and os.path.isfile(os.path.join(partial, MARKER)):
                self.resumed = True
                return partial
        else:
            partial = f"{self.final}.partial-{os.getpid()}-{secrets.token_hex(4)}"
        try:
            os.mkdir(partial)
            with open(os.path.join(partial, MARKER), "w", encoding="utf-8") as f:
                f.write("written by the ANGIE add-on; this folder is replaced by the next run\n")
        except OSError as e:
            shutil.rmtree(partial, ignore_errors=True)
            raise AngieInputError(_os_error_message(e, "the output folder", parent)) from None
        return partial

    def commit(self) -> str:
        """Swap the partial folder in as the final folder; returns the final path."""
        with self._swap:
            return self._commit()

    def _commit(self) -> str:
        if self.committed:
            return self.final
        if self.partial is None:
            raise RuntimeError("commit() outside the with block")
        self._check_final()
        shutil.rmtree(os.path.join(self.partial, RESUME_STATE), ignore_errors=True)
        parent = os.path.dirname(self.final)
        old = None
        try:
            if os.path.isdir(self.final):
                old = f"{self.final}.old-{os.getpid()}-{secrets.token_hex(4)}"
                os.rename(self.final, old)
            try:
                os.rename(self.partial, self.final)
            except OSError:
                if old is not None:
                    os.rename(old, self.final)     # put the previous result back
                    old = None
                raise
        except OSError as e:
            raise AngieInputError(_os_error_message(e, "the result", parent)) from None
        self.committed = True
        self.partial = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.final

    def abort(self) -> None:
        """Remove the partial folder (a resumable one is kept for the next run)."""
        with self._swap:
            if self.partial is not None and not self.committed:
                if self.resume_key is None:
                    _remove_tree(self.partial)
                self.partial = None

    def abandon(self) -> bool:
        """From any thread, right before the process exits without unwinding (a cancel
        or a dead parent that the main thread did not honour in time): `abort()` and
        release the lock, unless the result was already swapped in.  Returns whether
        it was (the job is complete)."""
        with self._swap:
            if not self.committed:
                self.abort()
            self.lock.release()
            return self.committed

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            self.abort()
        finally:
            self.lock.release()
        return False


#: the folder inside a resumable partial folder with what a resumed run reads back
#: (removed before the swap, so a finished result never carries it)
RESUME_STATE = ".resume"


def resume_folders(final_dir) -> list[str]:
    """The `<final>.partial-resume-*` folders next to final_dir."""
    final_dir = os.path.abspath(os.fspath(final_dir)).rstrip(os.sep) or os.sep
    parent, base = os.path.split(final_dir)
    try:
        names = os.listdir(parent)
    except OSError:
        return []
    head = base + ".partial-resume-"
    return sorted(os.path.join(parent, n) for n in names if n.startswith(head))


def _remove_tree(path: str) -> None:
    """Rename out of the way first (a writer thread still running can then no longer add
    files under the old name), then delete; what cannot be deleted now carries a dead
    pid's `.old-` name that cleanup_stale removes next time."""
    parent, base = os.path.split(path)
    trash = os.path.join(parent, base.split(".partial-")[0] + f".old-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        os.rename(path, trash)
    except OSError:
        trash = path
    for _ in range(3):
        shutil.rmtree(trash, ignore_errors=True)
        if not os.path.lexists(trash):
            return


# --------------------------------------------------------------------------- a job's files
from .regions_file import RegionsFile  # noqa: E402  (FrameFiles writes it)


class FrameFiles:
    """The files of a job's frames: folder/frames, folder/overlay (opts.overlay) and
    folder/regions.json, written batch by batch in frame order."""

    def __init__(self, folder, opts, n_frames: int, width: int, height: int,
                 num_regions: int, provenance: dict | None = None, region_parts=None):
        from .overlay import draw_regions
        from .provenance import writer_options
        self._draw = draw_regions
        self.opts = opts
        fkw, okw = writer_options(provenance, getattr(opts, "watermark", True), folder)
        self.frames_w = SequenceWriter(os.path.join(folder, "frames"), opts.fmt, **fkw)
        self.overlay_w = SequenceWriter(os.path.join(folder, "overlay"), opts.fmt, **okw) if opts.overlay else None
        self.regions = RegionsFile(os.path.join(folder, "regions.json"), opts.fps, n_frames, width,
                                   height, num_regions,
                                   {"region_parts": list(region_parts)} if region_parts else None)
        self.written = 0
        self._lock = threading.Lock()

    def write_batch(self, start: int, imgs: np.ndarray, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        """imgs (B, H, W, 3) float32 in [0, 1] are frames start+1 .. start+B; mu_px
        (B, K, 2) and cov_px (B, K, 2, 2) their regions in pixels.  imgs None: only the
        regions (frames a resumed job kept)."""
        self.add_regions(mu_px, cov_px)
        if imgs is not None:
            for j in range(imgs.shape[0]):
                self.write_frame(start + j + 1, imgs[j], mu_px[j], cov_px[j])

    def add_regions(self, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        """The regions.json lines of the next frames, (B, K, 2) and (B, K, 2, 2): one
        caller at a time, in frame order."""
        for j in range(mu_px.shape[0]):
            self.regions.add(mu_px[j], cov_px[j])

    def write_frame(self, number: int, img: np.ndarray, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        """Frame `number` (from 1) and its overlay; img (H, W, 3), mu_px (K, 2), cov_px
        (K, 2, 2).  Safe to call from several threads at once (for distinct numbers)."""
        o = self.opts
        self.frames_w.write(number, img)
        if self.overlay_w is not None:
            h, w = img.shape[:2]
            ov = self._draw(mu_px, cov_px, w, h, colors=o.overlay_colors,
                            line_width=o.overlay_width, labels=o.overlay_labels)
            self.overlay_w.write(number, ov)
        with self._lock:
            self.written += 1

    def close(self) -> None:
        self.regions.close()

    def discard(self) -> None:
        self.regions.discard()


def adopt_frames(folder, n_frames: int, fmt: str, overlay: bool) -> int:
    """A resumed job's folder: the number N of leading frames 1..N that are complete
    (frames/ and, with overlay, overlay/; each file was written under a temp name and
    renamed, so a final name means a complete file).  Temp files and frames after N
    are removed; regions.json is rewritten by the run."""
    subs = ["frames"] + (["overlay"] if overlay else [])
    have = []
    for sub in subs:
        d = os.path.join(folder, sub)
        names = set(os.listdir(d)) if os.path.isdir(d) else set()
        for name in names:
            if name.startswith("."):
                _silent_remove(os.path.join(d, name))
        have.append(names)
    n = 0
    while n < n_frames and all(f"frame_{n + 1:06d}.{fmt}" in names for names in have):
        n += 1
    for sub, names in zip(subs, have):
        for name in names:
            stem = name[len("frame_"):].split(".")[0]
            if name.startswith("frame_") and stem.isdigit() and (int(stem) > n or not name.endswith("." + fmt)):
                _silent_remove(os.path.join(folder, sub, name))
    if not overlay:
        shutil.rmtree(os.path.join(folder, "overlay"), ignore_errors=True)
    return n


#: most writer threads `auto_writers` gives: PNG/EXR encoding of 256-px frames costs
#: 5-15 ms, so 8 threads write over 500 frames/s, more than a GPU renders at that size
MAX_AUTO_WRITERS = 8


def auto_writers(device_type: str, cores: int | None = None) -> int:
    """The writer threads of `writers` 0 (auto) for rendering on `device_type`.

    CPU: the networks already take every core and one writer thread, overlapping them,
    keeps up; a second only takes cores from torch (2 shared cores, stream_frames with
    1 vs 2 writers: 64 px 119 vs 103 fps, 128 px 48.9 vs 49.2 fps).  So 1, and one per 8
    cores from 16 cores on (not measured: no such machine).  GPU: the rendering thread
    needs about one core to feed it and the rest can encode (not measured: no GPU)."""
    cores = int(cores or os.cpu_count() or 1)
    if device_type == "cpu":
        return 1 if cores < 16 else min(4, cores // 8)
    return max(1, min(MAX_AUTO_WRITERS, cores - 1))


def resolve_writers(writers, device_type: str) -> int:
    """`writers` of the job options: 0 or None = auto (`auto_writers`), else that many."""
    import operator
    try:
        n = operator.index(0 if writers is None else writers)
    except TypeError:
        n = -1
    if n < 0 or isinstance(writers, bool):
        raise AngieInputError(f"writers {writers!r} must be a whole number, 0 (auto) or more")
    return n or auto_writers(device_type)


class FrameWriter:
    """The writer of a job's frames: `put` batches from the rendering thread, written in
    other threads, so rendering overlaps writing and memory stays bounded (`max_batches`
    batches wait; rendering waits only when the writers are that far behind).

    One dispatcher thread takes the batches in order and writes regions.json itself (one
    writer, frame order).  With `writers` 1 it writes the frames too, one after the
    other; with more it hands each frame to one of `writers` threads, which finish in
    any order.  Threads, not processes: OpenImageIO's write_image and numpy's array
    operations release the GIL, and encoding is most of a frame's cost (README,
    "Performance").  Each file is written under a temp name and renamed, so a frame file
    is complete or absent whatever the order; `complete` is the number of leading frames
    (from 1) whose files are all written, which is what `adopt_frames` finds on disk
    after a crash.  An error in any thread (disk full, ...) is raised in the rendering
    thread by the next `put` or by `close`; after it, frames not started are skipped."""

    def __init__(self, files: FrameFiles, max_batches: int = 2, writers: int = 1):
        self.files = files
        self.writers = max(1, int(writers))
        self.q: queue.Queue = queue.Queue(maxsize=max(1, int(max_batches)))
        self.error: BaseException | None = None
        self.busy_s = 0.0                     # thread-seconds spent writing, all threads
        self.complete = 0
        self._stop = False
        self._lock = threading.Lock()
        self._done: set[int] = set()          # frames written past `complete` (out of order)
        self.pool: list[threading.Thread] = []
        if self.writers > 1:
            # at most `writers` frames wait for a thread: with the running ones and the
            # dispatcher's batch, memory stays a few batches whatever the writer count
            self.tasks: queue.Queue = queue.Queue(maxsize=self.writers)
            self.pool = [threading.Thread(target=self._work, name=f"angie-writer-{i + 1}", daemon=True)
                         for i in range(self.writers)]
            for t in self.pool:
                t.start()
        self.thread = threading.Thread(target=self._run, name="angie-writer", daemon=True)
        self.thread.start()

    def put(self, start: int, imgs: np.ndarray, mu_px: np.ndarray, cov_px: np.ndarray) -> None:
        if self.error is not None:
            raise self.error
        self.q.put((start, imgs, mu_px, cov_px))

    def _fail(self, e: BaseException) -> None:
        with self._lock:
            if self.error is None:            # the first error is the one reported
                self.error = e

    def _written(self, number: int, seconds: float) -> None:
        """Frame `number` is on disk: advance `complete` over the frames now contiguous."""
        with self._lock:
            self.busy_s += seconds
            self._done.add(number)
            while self.complete + 1 in self._done:
                self._done.discard(self.complete + 1)
                self.complete += 1

    def _failing(self) -> bool:
        return self.error is not None or self._stop

    def _run(self) -> None:
        try:
            while True:
                item = self.q.get()
                if item is None:
                    return
                if self._failing():
                    continue                  # drain: the job is failing
                self._batch(*item)
        finally:
            for _ in self.pool:
                self.tasks.put(None)
            for t in self.pool:
                t.join()

    def _batch(self, start, imgs, mu_px, cov_px) -> None:
        t = time.perf_counter()
        try:
            self.files.add_regions(mu_px, cov_px)
        except BaseException as e:            # noqa: BLE001 - handed to the rendering thread
            self._fail(e)
            return
        with self._lock:
            self.busy_s += time.perf_counter() - t
        n = mu_px.shape[0]
        if imgs is None:                      # a resumed job's frames, on disk already
            for j in range(n):
                self._written(start + j + 1, 0.0)
            return
        for j in range(n):
            task = (start + j + 1, imgs[j], mu_px[j], cov_px[j])
            if self.pool:
                self.tasks.put(task)
            elif not self._failing():
                self._frame(*task)

    def _work(self) -> None:
        while True:
            task = self.tasks.get()
            if task is None:
                return
            if not self._failing():
                self._frame(*task)

    def _frame(self, number, img, mu_px, cov_px) -> None:
        t = time.perf_counter()
        try:
            self.files.write_frame(number, img, mu_px, cov_px)
        except BaseException as e:            # noqa: BLE001 - handed to the rendering thread
            self._fail(e)
            return
        self._written(number, time.perf_counter() - t)

    def close(self) -> None:
        """Wait for every frame to be written; raises the writers' error, if any."""
        self.q.put(None)
        self.thread.join()
        if self.error is not None:
            raise self.error
        self.files.close()

    def abort(self) -> None:
        """Stop: frames not started are dropped, frames being written are finished
        (complete files only), regions.json is left unfinished."""
        self._stop = True
        self.q.put(None)
        self.thread.join()
        self.files.discard()
