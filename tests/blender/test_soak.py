"""50 Generate jobs one after another in one session (issue 19), the real worker each time.

Tiny inputs keep it short: 80 ms of digital silence (2 frames at 25 fps; silence takes
the onset features' short path) on the random tiny model.  After the first job and after
the last: app handlers, the add-on's registered classes, its redraw timer and draw
handler, running workers, Python threads, open file descriptors, child processes (all
counted) must be the same; the resident size within 50 MB; the scene holds one pair of
generated strips.  ANGIE_SOAK_JOBS changes the count (default 50).
"""
import gc
import os
import threading
import wave

import bpy
import pytest

from angie_bpy import addon_module, configure, generated, needs_audio, new_scene, reset_blender

pytestmark = needs_audio
JOBS = int(os.environ.get("ANGIE_SOAK_JOBS", "50"))


def _children() -> int:
    me = str(os.getpid())
    n = 0
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                with open(f"/proc/{pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            n += fields[1] == me                  # fields: state, ppid, ...
    return n


def _snapshot():
    gc.collect()
    h = bpy.app.handlers
    env = addon_module("addon.env")
    overlay = addon_module("addon.overlay")
    worker = addon_module("operators.worker")
    with open("/proc/self/statm") as f:
        rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    return {
        "handlers": {n: len(getattr(h, n)) for n in dir(h)
                     if not n.startswith("_") and isinstance(getattr(h, n), list)},
        "classes": sorted(n for n in dir(bpy.types) if n.startswith("ANGIE_")),
        "redraw_timer": bpy.app.timers.is_registered(env._poll_redraw),
        "draw_handler": overlay._handle is not None,
        "workers": len(worker.ACTIVE),
        "threads": threading.active_count(),
        "fds": len(os.listdir("/proc/self/fd")),
        "children": _children(),
    }, rss


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="counts file descriptors in /proc")
def test_fifty_jobs_leak_nothing(media, tiny_model, tmp_path):
    reset_blender()
    wav = str(tmp_path / "silence.wav")
    with wave.open(wav, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes(b"\0\0" * 1280)
    scene, _ = new_scene(25, wav)
    scene.render.resolution_x = scene.render.resolution_y = 64
    out = str(tmp_path / "out")
    configure(scene, media["png"], tiny_model, out, "PNG")
    first = rss0 = None
    for i in range(JOBS):
        assert bpy.ops.angie.generate() == {"FINISHED"}, i
        if i == 0:
            first, rss0 = _snapshot()
    last, rss = _snapshot()
    assert last == first
    assert last["workers"] == 0 and last["children"] == 0
    assert rss - rss0 < 50, f"resident size grew by {rss - rss0:.1f} MB over {JOBS} jobs"
    assert len(generated(bpy.context.scene)) == 2
    assert sorted(os.listdir(tmp_path)) == ["out", "silence.wav"]
