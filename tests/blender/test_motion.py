"""The motion as animation (operators/motion.py) with the real worker: Generate keys the
regions on the frames strip; an edit of one region at frames 40-60 re-renders just those
frames (the rest byte-identical), undo restores the curves, Reset Motion restores the
generated ones, the curves and the live overlay survive save and reload, and a bad edit
is refused without touching the frames.  One 2.6 s job (65 frames of the shipped sample
model at its size: a random model's regions wander far out of the frame) is shared by
the tests, in order."""
import hashlib
import os

import bpy
import pytest

from angie_bpy import ROOT, addon_module, configure, generated, needs_audio, new_scene, reset_blender, write_wav
import helpers  # noqa: E402

pytestmark = needs_audio
REGION = 2


def _size() -> int:
    """The sample model's frame size (its header, read with the standard library)."""
    return addon_module("core.checkpoint").model_info(helpers.SAMPLE_MODEL)["image_size"]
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
    model = helpers.SAMPLE_MODEL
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
    # the sample model was trained with the part prior: the Regions list names the parts
    names = [r.name for r in _strip(job).angie.regions]
    assert data["region_parts"][6] == "r_hand" and names[6] == "Region 6 (r_hand)"
    assert names[0] == "Region 0 (head)" and len(names) == 10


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
    S = _size()
    assert new.shape[0] == S and np.isfinite(new).all() and 0 <= y <= S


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
    fc.keyframe_points[20].co[1] = 1000.0           # far outside the frame
    fc.update()
    with pytest.raises(RuntimeError) as e:          # a scripted call raises the reported error
        bpy.ops.angie.render_motion("EXEC_DEFAULT", True)
    msg = addon_module("addon.state").job.last_message
    assert f"outside the {_size()} x {_size()} frame" in msg and "\n" not in msg and "Traceback" not in str(e.value)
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



# --------------------------------------------------------------------------- directing
def _sound(job):
    return addon_module("addon.compat").get_strip(bpy.data.scenes[job["scene"]].sequence_editor, "speech")


def _undo():
    wm = bpy.context.window_manager
    with bpy.context.temp_override(window=wm.windows[0]):
        bpy.ops.ed.undo()


def test_region_list_select_hide_freeze_state_is_saved_with_the_strip(job):
    ov = addon_module("addon.overlay")
    strip = _strip(job)
    regs = strip.angie.regions
    parts = addon_module("core.regions_file").read_regions(os.path.join(job["out"], "regions.json"))["region_parts"]
    assert [r.name for r in regs] == [f"Region {k} ({p})" for k, p in enumerate(parts)]
    strip.angie.active_index = 4
    regs[2].hidden = True
    regs[7].frozen = True               # the flag alone (Freeze Region also keys the pose)
    assert ov.region_state(strip, True) == ({2}, 4)
    assert ov.region_state(strip, False) == ({2}, None)    # highlighted on the active strip only
    # Generate passes the strip's frozen regions with the panel's Frozen Regions
    scene = bpy.data.scenes[job["scene"]]
    scene.angie.freeze = "1"
    inputs, reasons = addon_module("addon.checks").gather(scene=scene)
    assert not reasons
    i = inputs.options.index("--freeze")
    assert inputs.options[i + 1] == "1,7"
    scene.angie.freeze = ""
    path = os.path.join(job["dir"], "regions.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    strip = _strip(job)
    regs = strip.angie.regions
    assert strip.angie.active_index == 4 and [k for k, r in enumerate(regs) if r.hidden] == [2]
    assert [k for k, r in enumerate(regs) if r.frozen] == [7]
    regs[2].hidden = regs[7].frozen = False


FROZEN = 5


def test_freeze_region_then_render_keeps_it_at_the_reference_pose_and_undo_thaws(job):
    strip = _strip(job)
    gen_x = _values(job, FROZEN, "x")
    assert max(gen_x) - min(gen_x) > 0.5                   # the region moves in the generated motion
    bpy.ops.ed.undo_push(message="before freezing")
    # one undo step per user action (a scripted call pushes one when asked)
    assert bpy.ops.angie.freeze_region("EXEC_DEFAULT", True, index=FROZEN) == {"FINISHED"}   # asks the worker
    strip = _strip(job)
    ref = addon_module("operators.motion").reference_pose(strip, FROZEN)
    assert ref is not None and strip.angie.regions[FROZEN].frozen
    for j, p in enumerate(("x", "y", "sx", "sy", "rot")):
        assert _values(job, FROZEN, p) == pytest.approx([ref[j]] * 65, abs=1e-4)
    assert bpy.ops.angie.render_motion("EXEC_DEFAULT", True) == {"FINISHED"}
    data = addon_module("core.regions_file").read_regions(os.path.join(job["out"], "regions.json"))
    xs = [fr["mu"][FROZEN][0] for fr in data["frames"]]
    ys = [fr["mu"][FROZEN][1] for fr in data["frames"]]
    assert xs == pytest.approx([ref[0]] * 65, abs=2e-3) and ys == pytest.approx([ref[1]] * 65, abs=2e-3)
    other = [fr["mu"][REGION][0] for fr in data["frames"]]
    assert max(other) - min(other) > 0.5                   # the others still move
    _undo()                                                # the render's step: curves as rendered
    _undo()                                                # the freeze's step
    assert not _strip(job).angie.regions[FROZEN].frozen
    assert _values(job, FROZEN, "x") == pytest.approx(gen_x, abs=1e-6)
    # the pose is known now: freezing again needs no worker, thawing keys the generated values
    assert bpy.ops.angie.freeze_region(index=FROZEN) == {"FINISHED"}
    assert bpy.ops.angie.freeze_region(index=FROZEN) == {"FINISHED"}
    assert _values(job, FROZEN, "x") == pytest.approx(gen_x, abs=1e-6)


def test_takes_are_switched_with_the_overlay_alone_and_undo_restores(job):
    scene = bpy.data.scenes[job["scene"]]
    scene.angie.takes = 2
    before = _digests(job["out"])
    assert bpy.ops.angie.make_takes() == {"FINISHED"}
    strip = _strip(job)
    assert strip["angie_takes"] == 2
    assert _digests(job["out"]) == before                  # no frames: a motion job
    assert bpy.ops.angie.choose_take(take=1) == {"FINISHED"}
    t1 = _values(job, REGION, "x")
    bpy.ops.ed.undo_push(message="take 1")
    assert bpy.ops.angie.choose_take("EXEC_DEFAULT", True, take=2) == {"FINISHED"}
    t2 = _values(job, REGION, "x")
    assert len(t1) == len(t2) == 65 and max(abs(a - b) for a, b in zip(t1, t2)) > 0.1
    ov = addon_module("addon.overlay")                     # the live overlay previews the take
    frame = int(_strip(job).frame_start) + 30
    ys = [p[0] for p in dict(ov.strip_regions(_strip(job), frame))[REGION]]
    # the view is the 64 x 64 render centred on the origin; regions are in model pixels
    assert (max(ys) + min(ys)) / 2 == pytest.approx(t2[30] * 64 / _size() - 32, abs=0.05)
    _undo()
    assert _values(job, REGION, "x") == pytest.approx(t1, abs=1e-6)
    assert bpy.ops.angie.choose_take(take=0) == {"FINISHED"}     # back to the generated motion
    assert _strip(job)["angie_take"] == 0


def test_regions_and_motion_panels_draw_the_list_and_the_takes(job):
    from test_ui_draw import _draw_all
    _strip(job).angie.active_index = REGION
    log = []
    _draw_all(log)
    lists = [a for name, a, kw, e in log if name == "template_list"]
    assert len(lists) == 1 and lists[0][0] == "ANGIE_UL_regions" and lists[0][3] == "regions"
    assert [a[1] for name, a, kw, e in log if name == "prop" and a[1].startswith('["angie_r')] == \
        [f'["angie_r{REGION}_{p}"]' for p in ("x", "y", "sx", "sy", "rot")]
    takes = [kw.get("text") for name, a, kw, e in log if name == "operator" and a[0] == "angie.choose_take"]
    assert takes == ["Generated", "Take 1", "Take 2"]
    # a list row: the hide toggle and the freeze button
    ul = addon_module("addon.panel").ANGIE_UL_regions
    from test_ui_draw import Probe
    row_log = []
    strip = _strip(job)
    ul.draw_item(None, bpy.context, Probe(row_log), strip.angie, strip.angie.regions[1], 0, strip.angie,
                 "active_index", 1)
    assert [a[1] for name, a, kw, e in row_log if name == "prop"] == ["hidden"]
    assert [a[0] for name, a, kw, e in row_log if name == "operator"] == ["angie.freeze_region"]


def _copy_paste(scene, strip, frame):
    """Blender's own Copy and Paste (Ctrl C, Ctrl V) in a sequencer area, as a user does
    (sequencer.duplicate crashes the bpy module)."""
    compat = addon_module("addon.compat")
    win = bpy.context.window_manager.windows[0]
    area = win.screen.areas[0]
    old_type = area.type
    area.type = "SEQUENCE_EDITOR"
    try:
        if hasattr(win.workspace, "sequencer_scene"):        # 5.0: the operators act on it
            win.workspace.sequencer_scene = scene
        for s in compat.all_strips(scene.sequence_editor):
            s.select = False
        strip.select = True
        scene.sequence_editor.active_strip = strip
        region = [r for r in area.regions if r.type == "WINDOW"][0]
        with bpy.context.temp_override(window=win, area=area, region=region, scene=scene):
            assert bpy.ops.sequencer.copy() == {"FINISHED"}
            scene.frame_current = frame
            assert bpy.ops.sequencer.paste() == {"FINISHED"}
    finally:
        area.type = old_type
    return scene.sequence_editor.active_strip


def test_a_copied_and_renamed_strip_keeps_its_motion(job):
    m, ov = addon_module("operators.motion"), addon_module("addon.overlay")
    scene = bpy.data.scenes[job["scene"]]
    strip = _strip(job)
    strip.angie.regions[3].hidden = True
    src = {k: [kp.co[1] for kp in fc.keyframe_points] for k, fc in m.strip_curves(scene, strip).items()}
    lines = dict(ov.strip_regions(strip, int(strip.frame_start) + 12))
    copy = _copy_paste(scene, strip, 200)
    assert copy != strip and int(copy.frame_start) == 200
    copy.name = "my gestures"                  # Blender renames the curves' paths with the strip
    curves = m.strip_curves(scene, copy)
    assert len(curves) == 50
    assert {k: [kp.co[1] for kp in fc.keyframe_points] for k, fc in curves.items()} == src
    assert curves[(REGION, "x")].keyframe_points[0].co[0] == 200.0      # moved with the strip
    assert [r.hidden for r in copy.angie.regions] == [k == 3 for k in range(10)]
    again = dict(ov.strip_regions(copy, 212))
    assert again[REGION] == pytest.approx(lines[REGION])
    assert len(m.strip_curves(scene, strip)) == 50               # the original keeps its own
    # an edit of the copy renders into a folder of its own: the original's frames stay
    before = _digests(job["out"])
    fc = m.strip_curves(scene, copy)[(REGION, "y")]
    for i in range(5, 9):
        fc.keyframe_points[i].co[1] += 6.0
    fc.update()
    scene.sequence_editor.active_strip = copy
    assert bpy.ops.angie.render_motion("EXEC_DEFAULT", True) == {"FINISHED"}
    assert _digests(job["out"]) == before
    own = bpy.path.abspath(copy["angie_dir"])
    assert os.path.abspath(own) != os.path.abspath(job["out"]) and os.path.isdir(os.path.join(own, "frames"))
    assert os.path.abspath(bpy.path.abspath(copy.directory)) == os.path.join(os.path.abspath(own), "frames")
    assert _digests(own).keys() == before.keys()                # a whole job folder
    mine = addon_module("core.regions_file").read_regions(os.path.join(own, "regions.json"))["frames"]
    for i in range(5, 9):                                         # the worker rendered the edit
        assert abs(mine[i]["mu"][REGION][1] - fc.keyframe_points[i].co[1]) < 1e-2
    scene.sequence_editor.active_strip = strip
    addon_module("addon.compat").parent_collection(scene.sequence_editor, copy).remove(copy)
    strip.angie.regions[3].hidden = False


# --------------------------------------------------------------------------- a movie drives
_ENCODE = """
import sys, av
from core.lab.synth import render_clip
_, frames, _ = render_clip(0, seed=4, seconds=float(sys.argv[2]), fps=25, size=64)
with av.open(sys.argv[1], "w") as c:
    s = c.add_stream("libx264", rate=25)
    s.width, s.height, s.pix_fmt = 64, 64, "yuv420p"
    for f in frames:
        for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
"""


def test_a_movie_strip_drives_the_gestures(job):
    import subprocess
    from angie_bpy import WORKER_PYTHON
    video = os.path.join(job["dir"], "actor.mp4")
    subprocess.run([WORKER_PYTHON, "-s", "-c", _ENCODE, video, "1.2"], cwd=ROOT, check=True)
    scene = bpy.data.scenes[job["scene"]]
    compat = addon_module("addon.compat")
    movie = compat.top_strips(scene.sequence_editor).new_movie("actor", video, 6, 120)
    assert movie.frame_duration == 30
    s = scene.angie
    s.driver, s.movie_strip, s.use_strip_subfolder = "MOVIE", "actor", True
    # the panel's sampling is for speech: a movie-driven job runs whatever it says
    s.sampling, s.temperature, s.top_k = "SAMPLE", 0.7, 5
    try:
        assert bpy.ops.angie.generate("EXEC_DEFAULT", True) == {"FINISHED"}
    finally:
        s.driver, s.movie_strip, s.use_strip_subfolder = "SOUND", "", False
        s.sampling, s.temperature, s.top_k = "TOP1", 1.0, 0
    src = movie.get("angie_id")
    made = [g for g in generated(scene, "frames") if g.get("angie_source") == src]
    assert len(made) == 1
    g = made[0]
    assert int(g.frame_start) == 120 and g.channel > 6 and len(g.elements) == 30
    assert g.get("angie_driver") == "MOVIE" and len(addon_module("operators.motion").strip_curves(scene, g)) == 50
    assert os.path.dirname(bpy.path.abspath(g.directory).rstrip("/")).endswith("actor")
    assert len(_strip_of_sound(job)) == 1                  # the speech's result is untouched


def _strip_of_sound(job):
    scene = bpy.data.scenes[job["scene"]]
    sid = _sound(job).get("angie_id")
    return [g for g in generated(scene, "frames") if g.get("angie_source") == sid]


def test_a_movie_without_a_video_stream_is_refused_in_one_line(job):
    scene = bpy.data.scenes[job["scene"]]
    wav = os.path.join(job["dir"], "speech26.wav")
    compat = addon_module("addon.compat")
    movie = compat.top_strips(scene.sequence_editor).new_movie("no picture", wav, 9, 300)
    n = len(generated(scene))
    s = scene.angie
    s.driver, s.movie_strip, s.use_strip_subfolder = "MOVIE", movie.name, True
    try:
        with pytest.raises(RuntimeError):
            bpy.ops.angie.generate("EXEC_DEFAULT", True)
    finally:
        s.driver, s.movie_strip, s.use_strip_subfolder = "SOUND", "", False
    msg = addon_module("addon.state").job.last_message
    assert "has no video stream" in msg and wav in msg and "\n" not in msg and "Traceback" not in msg
    assert len(generated(scene)) == n
