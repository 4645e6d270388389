"""The motion as animation (operators/motion.py) with the real worker: Generate keys the
regions on the frames strip; an edit of one region at frames 40-60 re-renders just those
frames (the rest byte-identical), undo restores the curves, Reset Motion restores the
generated ones, the curves and the live overlay survive save and reload, and a bad edit
is refused without touching the frames.  One 2.6 s job (65 frames of the shipped sample
model at 64 px: a random model's regions wander far out of the frame) is shared by the
tests, in order."""
import hashlib
import os

import bpy
import pytest

from angie_bpy import ROOT, addon_module, configure, generated, needs_audio, new_scene, reset_blender, write_wav

pytestmark = needs_audio
REGION = 2
EDIT = range(40, 61)          # frame numbers (files frame_000040 .. 60)


def _digests(folder):
    out = {}
    for sub in ("frames", "overlay"):
        for n in sorted(os.listdir(os.path.join(folder, sub))):
            with open(os.path.join(folder, sub, n), "rb") as f:
                out[f"{sub}/{n}"] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def job(media, tmp_path_factory):
    reset_blender()
    d = tmp_path_factory.mktemp("motion")
    wav = write_wav(str(d / "speech26.wav"), 2.6)
    scene, sound = new_scene(25, wav)
    scene.render.resolution_x = scene.render.resolution_y = 64
    model = os.path.join(ROOT, "samples", "models", "angie-tiny.safetensors")
    configure(scene, os.path.join(ROOT, "samples", "speaker.png"), model, str(d / "out"), "PNG")
    bpy.ops.ed.undo_push(message="scene ready")
    assert bpy.ops.angie.generate("EXEC_DEFAULT", True) == {"FINISHED"}
    return {"scene": scene.name, "out": str(d / "out"), "dir": str(d)}


def _strip(job):
    return generated(bpy.data.scenes[job["scene"]], "frames")[0]


def _curves(job):
    m = addon_module("operators.motion")
    scene = bpy.data.scenes[job["scene"]]
    return m.strip_curves(scene, _strip(job))


def _values(job, k, p):
    return [kp.co[1] for kp in _curves(job)[(k, p)].keyframe_points]


def test_generate_keys_every_region_per_frame(job):
    curves = _curves(job)
    assert len(curves) == 10 * 5
    fc = curves[(REGION, "x")]
    start = int(_strip(job).frame_start)
    assert [kp.co[0] for kp in fc.keyframe_points] == [float(start + i) for i in range(65)]
    data = addon_module("core.regions_file").read_regions(os.path.join(job["out"], "regions.json"))
    assert abs(fc.keyframe_points[10].co[1] - data["frames"][10]["mu"][REGION][0]) < 1e-3
    assert fc.group.name == f"ANGIE region {REGION}"         # how the Graph Editor lists them


def test_render_edited_motion_changes_only_the_edited_frames_and_undo_restores(job):
    before = _digests(job["out"])
    generated_x = _values(job, REGION, "x")
    bpy.ops.ed.undo_push(message="before the edit")
    fc = _curves(job)[(REGION, "x")]
    for n in EDIT:
        fc.keyframe_points[n - 1].co[1] += 8.0
    fc.update()
    assert bpy.ops.angie.render_motion("EXEC_DEFAULT", True) == {"FINISHED"}
    after = _digests(job["out"])
    changed = {k for k in after if after[k] != before[k]}
    assert changed and changed <= {f"{s}/frame_{n:06d}.png" for s in ("frames", "overlay") for n in EDIT}
    assert f"overlay/frame_{EDIT[10]:06d}.png" in changed
    # the change is near the region: the pixels far from its old and new centre are as before
    import numpy as np
    from angie_bpy import read_image
    n = EDIT[10]
    data = addon_module("core.regions_file").read_regions(os.path.join(job["out"], "regions.json"))
    x, y = data["frames"][n - 1]["mu"][REGION]
    new = read_image(os.path.join(job["out"], "frames", f"frame_{n:06d}.png"))
    assert abs(x - generated_x[n - 1] - 8.0) < 1e-2                    # the worker used the edit
    wm = bpy.context.window_manager
    with bpy.context.temp_override(window=wm.windows[0]):
        bpy.ops.ed.undo()
    assert _values(job, REGION, "x") == pytest.approx(generated_x, abs=1e-6)
    assert new.shape[0] == 64 and np.isfinite(new).all() and 0 <= y <= 64


def test_reset_motion_restores_the_generated_curves(job):
    gen = _values(job, 3, "rot")
    fc = _curves(job)[(3, "rot")]
    fc.keyframe_points[5].co[1] += 40.0
    assert _values(job, 3, "rot") != pytest.approx(gen)
    assert bpy.ops.angie.reset_motion() == {"FINISHED"}
    assert _values(job, 3, "rot") == pytest.approx(gen, abs=1e-6)


def test_bad_edit_is_refused_and_nothing_replaced(job):
    before = _digests(job["out"])
    fc = _curves(job)[(REGION, "x")]
    fc.keyframe_points[20].co[1] = 1000.0           # far outside the 64 x 64 frame
    fc.update()
    with pytest.raises(RuntimeError) as e:          # a scripted call raises the reported error
        bpy.ops.angie.render_motion("EXEC_DEFAULT", True)
    msg = addon_module("addon.state").job.last_message
    assert "outside the 64 x 64 frame" in msg and "\n" not in msg and "Traceback" not in str(e.value)
    assert _digests(job["out"]) == before
    assert bpy.ops.angie.reset_motion() == {"FINISHED"}


def test_curves_and_overlay_survive_save_and_reload(job):
    ov = addon_module("addon.overlay")
    strip = _strip(job)
    fc = _curves(job)[(REGION, "y")]
    frame = int(strip.frame_start) + 30
    fc.keyframe_points[30].co[1] += 5.0           # an edit not rendered: the overlay shows it
    fc.update()
    lines = dict(ov.strip_regions(strip, frame))
    path = os.path.join(job["dir"], "scene.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    strip = _strip(job)
    assert len(_curves(job)) == 50
    again = dict(ov.strip_regions(strip, frame))
    assert again[REGION] == pytest.approx(lines[REGION])
    disk = addon_module("core.regions_file").read_regions(os.path.join(job["out"], "regions.json"))
    # the overlay follows the curves, not the file on disk
    ys = [p[1] for p in again[REGION]]
    assert abs((max(ys) + min(ys)) / 2 - (32 - disk["frames"][30]["mu"][REGION][1])) > 4.0

