"""A running job's scene changes under it (issue 19), with the real worker process.

The job is started as the operator starts it (checks.gather + JobRun: the worker runs
while Blender goes on), then the sound strip is deleted, the scene deleted, another
.blend opened or the file reverted; when the worker has finished, `finish` (what the
operator calls with the worker's result) must add nothing to any scene, say so in one
line that names the output folder, and raise nothing; the frames stay on disk.  Before
the change, the same file or scene name would have received the strips.
"""
import os

import bpy
import numpy as np
import pytest

from angie_bpy import addon_module, configure, generated, needs_audio, new_scene, reset_blender

pytestmark = needs_audio


@pytest.fixture(scope="module")
def short_wav(tmp_path_factory):
    import wave
    path = str(tmp_path_factory.mktemp("short") / "speech.wav")
    t = np.arange(int(0.2 * 16000)) / 16000
    pcm = (0.3 * np.sin(2 * np.pi * 180 * t) * 32767).astype("<i2")
    with wave.open(path, "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(16000)
        w.writeframes(pcm.tobytes())
    return path


def _start(out):
    checks = addon_module("addon.checks")
    gen = addon_module("operators.generate")
    inputs, reasons = checks.gather(bpy.context, "")
    assert not reasons, reasons
    return gen.JobRun(inputs, bpy.data.scenes[inputs.scene_name])


def _wait(run):
    while not run.worker.finished:
        run.worker.wait(0.25)
    res = run.worker.result()
    assert res.status == "done", (res, run.worker.stderr_tail())
    return res


def _no_strips_anywhere():
    return all(not generated(s) for s in bpy.data.scenes if s.sequence_editor is not None)


def _delete_sound(tmp_path):
    compat = addon_module("addon.compat")
    ed = bpy.context.scene.sequence_editor
    compat.top_strips(ed).remove(compat.get_strip(ed, "speech"))


def _delete_scene(tmp_path):
    old = bpy.context.scene
    other = bpy.data.scenes.new("other")
    bpy.context.window.scene = other
    bpy.data.scenes.remove(old)
    # a new scene of the same name, with a sound strip of the same name
    again, _ = new_scene(25, None)
    again.name = "Scene"


def _open_other(tmp_path):
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "other.blend"))


def _revert(tmp_path):
    bpy.ops.wm.revert_mainfile()


CHANGES = {"sound-strip-deleted": (_delete_sound, "sound strip 'speech' was removed"),
           "scene-deleted": (_delete_scene, "scene 'Scene' is gone"),
           "other-file-opened": (_open_other, "Another file was opened"),
           "file-reverted": (_revert, "Another file was opened (or the file reverted)")}


@pytest.mark.parametrize("change", list(CHANGES))
def test_result_is_not_put_into_the_wrong_scene(change, short_wav, media, tiny_model, tmp_path):
    reset_blender()
    scene, sound = new_scene(25, short_wav)
    scene.render.resolution_x = scene.render.resolution_y = 64
    out = str(tmp_path / "out")
    configure(scene, media["png"], tiny_model, out, "PNG")
    # the same scene and strip names in a saved file (the file the job started in, and
    # another one): only the job's own file and scene may receive its strips
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "other.blend"), copy=True)
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "edit.blend"))
    run = _start(out)
    try:
        act, named = CHANGES[change]
        act(tmp_path)
        _wait(run)
        ok, msg = addon_module("operators.generate").finish(run)
    finally:
        run.worker.kill_now()
        run.cleanup()
    assert not ok
    assert named in msg and out in msg and len(msg.splitlines()) == 1, msg
    assert _no_strips_anywhere()
    assert len(os.listdir(os.path.join(out, "frames"))) == 5      # kept on disk, as reported


def test_unchanged_scene_still_receives_the_result(short_wav, media, tiny_model, tmp_path):
    """The guard is not too strict: the same job untouched (an undo step on the way)."""
    reset_blender()
    scene, sound = new_scene(25, short_wav)
    scene.render.resolution_x = scene.render.resolution_y = 64
    configure(scene, media["png"], tiny_model, str(tmp_path / "out"), "PNG")
    bpy.ops.ed.undo_push(message="ready")
    run = _start(str(tmp_path / "out"))
    try:
        scene.frame_current = 3
        bpy.ops.ed.undo_push(message="moved")
        with bpy.context.temp_override(window=bpy.context.window_manager.windows[0]):
            bpy.ops.ed.undo()
        _wait(run)
        ok, msg = addon_module("operators.generate").finish(run)
    finally:
        run.worker.kill_now()
        run.cleanup()
    assert ok, msg
    assert len(generated(bpy.data.scenes["Scene"])) == 2
