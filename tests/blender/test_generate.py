"""The whole path with the real worker: `python -m core infer` on a random tiny model,
started by the installed add-on, on a scene with a real sound strip and a real PNG.

The worker is the slow part (torch start-up, audio features, frames on a 2-core CPU),
so the runs are few and shared: one module-scoped job at 24 fps (PNG) that the tests
below inspect in order (placement, undo, headless render, failing job), then a
regeneration of it at 30 fps as EXR (no duplicates, user strips kept, scene-linear
colour), then removal; `make generate` end to end (tools/generate.py -> the add-on's
CLI command) covers 25 fps, the saved .blend and the rendered preview."""
import json
import os
import subprocess
import sys

import bpy
import numpy as np
import pytest

from angie_bpy import (ROOT, SECONDS, WORKER_PYTHON, ZIP, addon_module, configure, generated,
                      needs_audio, new_scene, read_image, reset_blender)

pytestmark = needs_audio


def _counts(folder, fmt):
    return {sub: len([f for f in os.listdir(os.path.join(folder, sub)) if f.endswith("." + fmt)])
            for sub in ("frames", "overlay") if os.path.isdir(os.path.join(folder, sub))}


@pytest.fixture(scope="module")
def job24(media, tiny_model, tmp_path_factory):
    reset_blender()
    out = str(tmp_path_factory.mktemp("job24") / "out")
    scene, sound = new_scene(24, media["wav"])
    scene.render.resolution_x = scene.render.resolution_y = 64     # the tiny model's frame size
    scene.render.resolution_percentage = 100
    configure(scene, media["png"], tiny_model, out, "PNG")
    bpy.ops.ed.undo_push(message="scene ready")    # background mode starts the undo system on request
    # called as the UI calls it: with an undo push ('EXEC_DEFAULT', undo=True)
    assert bpy.ops.angie.generate("EXEC_DEFAULT", True) == {"FINISHED"}
    return {"scene": scene.name, "sound": sound.name, "out": out}


def _scene(job):
    return bpy.data.scenes[job["scene"]]


def _all(scene):
    return list(addon_module("addon.compat").all_strips(scene.sequence_editor))


def test_generate_places_strips_24fps(job24):
    compat = addon_module("addon.compat")
    scene = _scene(job24)
    sound = compat.get_strip(scene.sequence_editor, job24["sound"])
    frames, overlay = generated(scene, "frames"), generated(scene, "overlay")
    assert len(frames) == 1 and len(overlay) == 1
    f, o = frames[0], overlay[0]
    assert isinstance(f, compat.IMAGE_STRIP_CLASS) and isinstance(o, compat.IMAGE_STRIP_CLASS)
    assert isinstance(sound, compat.SOUND_STRIP_CLASS)
    assert (f.channel, o.channel) == (sound.channel + 1, sound.channel + 2)
    assert f.frame_start == o.frame_start == sound.frame_start
    n = round(SECONDS * 24)
    assert sound.frame_final_duration == n
    assert f.frame_final_duration == o.frame_final_duration == n
    assert o.blend_type == "ALPHA_OVER"
    assert f.colorspace_settings.name == o.colorspace_settings.name == "sRGB"
    assert f.alpha_mode == "STRAIGHT"
    assert _counts(job24["out"], "png") == {"frames": n, "overlay": n}
    assert os.path.isfile(bpy.path.abspath(os.path.join(f.directory, f.elements[0].filename)))
    assert os.path.isfile(bpy.path.abspath(os.path.join(o.directory, o.elements[-1].filename)))
    with open(os.path.join(job24["out"], "regions.json")) as fh:
        reg = json.load(fh)
    assert reg["n_frames"] == n and len(reg["frames"]) == n
    # the live overlay finds the regions of a frame and maps them into view space
    ov = addon_module("addon.overlay")
    lines = ov.strip_lines(f, int(f.frame_start))
    assert len(lines) == reg["num_regions"] and all(len(pts) == ov.SEGMENTS for pts in lines)
    assert all(abs(x) < 200 and abs(y) < 200 for pts in lines for x, y in pts)


def test_undo_removes_and_redo_restores_in_one_step(job24):
    wm = bpy.context.window_manager
    with bpy.context.temp_override(window=wm.windows[0]):
        bpy.ops.ed.undo()
        scene = _scene(job24)
        assert generated(scene) == []                   # the generation was one step
        assert [s.name for s in _all(scene)] == [job24["sound"]]
        bpy.ops.ed.redo()
    assert len(generated(_scene(job24))) == 2


def _render(scene, path):
    compat = addon_module("addon.compat")
    scene.render.filepath = path
    compat.set_image_output(scene.render.image_settings, "PNG")
    scene.render.image_settings.color_mode = "RGB"
    scene.render.use_sequencer = True
    scene.view_settings.view_transform = "Standard"
    bpy.ops.render.render(write_still=True, scene=scene.name)
    return read_image(path)


def test_headless_render_shows_the_overlay_over_the_frame(job24, tmp_path):
    scene = _scene(job24)
    frames = generated(scene, "frames")[0]
    overlay = generated(scene, "overlay")[0]
    scene.frame_current = int(frames.frame_start) + 5
    ov = read_image(os.path.join(job24["out"], "overlay", "frame_000006.png"))
    src = read_image(os.path.join(job24["out"], "frames", "frame_000006.png"))
    assert ov.shape[2] == 4
    with_ov = _render(scene, str(tmp_path / "with.png"))
    overlay.mute = True
    try:
        without = _render(scene, str(tmp_path / "without.png"))
    finally:
        overlay.mute = False
    assert with_ov.shape[:2] == ov.shape[:2] == (64, 64)
    assert np.abs(without[..., :3] - src[..., :3]).max() < 2.5 / 255   # the frame as it is
    a = ov[..., 3]
    outline = a > 0.9
    assert outline.any(), "the overlay has no opaque outline pixel"
    diff = np.abs(with_ov[..., :3] - without[..., :3]).max(axis=2)
    assert diff[outline].max() > 0.1                     # the overlay is visible there
    # where the outline is opaque the render shows the overlay's colour ...
    err = np.abs(with_ov[..., :3] - ov[..., :3]).max(axis=2)[outline]
    assert np.median(err) < 0.05
    # ... and where it is transparent, the generated frame
    assert diff[a == 0].max() < 2.5 / 255


def test_failing_job_leaves_the_scene_and_previous_result(job24, tmp_path):
    scene = _scene(job24)
    before = sorted((s.name, s.channel, s.get("angie_job")) for s in _all(scene))
    counts = _counts(job24["out"], "png")
    bad = tmp_path / "broken.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    good = scene.angie.image_path
    scene.angie.image_path = str(bad)
    try:
        with pytest.raises(RuntimeError) as err:
            bpy.ops.angie.generate()
    finally:
        scene.angie.image_path = good
    msg = str(err.value).strip()
    assert "broken.png" in msg and "Traceback" not in msg
    assert len(msg.splitlines()) == 1
    scene = _scene(job24)
    assert sorted((s.name, s.channel, s.get("angie_job")) for s in _all(scene)) == before
    assert _counts(job24["out"], "png") == counts
    assert not [p for p in os.listdir(os.path.dirname(job24["out"])) if ".partial" in p]


def test_regenerate_30fps_exr_replaces_and_keeps_user_strips(job24):
    compat = addon_module("addon.compat")
    scene = _scene(job24)
    top = compat.top_strips(scene.sequence_editor)
    try:
        user = top.new_effect("user title", "COLOR", 5, 1, length=40)
    except TypeError:
        user = top.new_effect("user title", "COLOR", 5, 1, frame_end=41)
    user.blend_alpha = 0.3
    sound = compat.get_strip(scene.sequence_editor, job24["sound"])
    sound.volume = 0.7
    old_job = generated(scene, "frames")[0]["angie_job"]
    compat.set_scene_fps(scene, 30)                     # the sound strip follows the rate
    scene.angie.output_format = "EXR"
    assert bpy.ops.angie.generate() == {"FINISHED"}
    scene = _scene(job24)
    gen = generated(scene)
    assert len(gen) == 2 and {g["angie_job"] for g in gen} != {old_job}
    f, o = generated(scene, "frames")[0], generated(scene, "overlay")[0]
    assert (f.channel, o.channel) == (2, 3)
    n = round(SECONDS * 30)
    assert f.frame_final_duration == o.frame_final_duration == n == sound.frame_final_duration
    assert f.colorspace_settings.name == o.colorspace_settings.name == compat.colorspace_linear()
    assert f.alpha_mode == o.alpha_mode == "PREMUL"
    assert _counts(job24["out"], "exr") == {"frames": n, "overlay": n}
    assert _counts(job24["out"], "png") == {"frames": 0, "overlay": 0}    # the folder was swapped
    user = compat.get_strip(scene.sequence_editor, "user title")
    assert user.channel == 5 and user.blend_alpha == pytest.approx(0.3)
    assert compat.get_strip(scene.sequence_editor, job24["sound"]).volume == pytest.approx(0.7)


def test_open_output_folder_and_remove_generated(job24, capfd):
    scene = _scene(job24)
    scene.sequence_editor.active_strip = generated(scene, "frames")[0]
    assert bpy.ops.angie.open_output_folder() == {"FINISHED"}      # background: prints it
    assert f"ANGIE: output folder {job24['out']}" in capfd.readouterr().out
    assert bpy.ops.angie.remove_generated() == {"FINISHED"}
    scene = _scene(job24)
    assert generated(scene) == []
    assert sorted(s.name for s in _all(scene)) == sorted([job24["sound"], "user title"])
    assert os.path.isdir(os.path.join(job24["out"], "frames"))       # the files stay


def test_cli_command_bad_input_is_one_line(fresh, media, tmp_path, capfd):
    cli = addon_module("operators.cli")
    rc = cli.cli_main(["generate", "--audio", media["wav"], "--image", str(tmp_path / "none.png"),
                       "--out", str(tmp_path / "o"), "--worker-python", WORKER_PYTHON])
    assert rc == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("angie: error:") and "none.png" in err[-1]
    assert cli.cli_main(["nonsense"]) == 2
    assert cli.cli_main(["generate", "--image", media["png"]]) == 2
    # a code choice outside the panel's ranges is refused, not clamped, before the scene changes
    for flags, says in ((["--temperature", "0"], "--temperature 0.0 must be between 0.01 and 10"),
                        (["--top-k", "-1"], "--top-k -1 must be between 1 and 4096")):
        capfd.readouterr()
        assert cli.cli_main(["generate", "--audio", media["wav"], "--image", media["png"],
                             "--out", str(tmp_path / "o"), "--sampling", "sample", *flags]) == 2
        err = capfd.readouterr().err.strip().splitlines()
        assert err and err[-1].startswith("angie: error:") and says in err[-1], err
        assert not (tmp_path / "o").exists()


def test_make_generate_end_to_end_25fps_with_render(fresh, media, tiny_model, tmp_path):
    """tools/generate.py (what `make generate` runs) in this bpy environment: it installs
    the zip into a private user folder and runs the add-on's registered CLI command."""
    out = tmp_path / "demo out"
    env = dict(os.environ, ANGIE_EXTENSION_ZIP=ZIP, ANGIE_WORKER_PYTHON=WORKER_PYTHON, BLENDER="")
    env.pop("BLENDER_USER_RESOURCES", None)
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "generate.py"),
                           "--audio", media["wav"], "--image", media["png"], "--out", str(out),
                           "--model", tiny_model, "--fps", "25", "--format", "png", "--render", "1"],
                          env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    n = round(SECONDS * 25)
    assert f"ANGIE: frames {n}/{n}" in proc.stdout               # background progress lines
    for p in ("scene.blend", "regions.json", "preview.mp4", f"frames/frame_{n:06d}.png",
              f"overlay/frame_{n:06d}.png"):
        assert (out / p).is_file(), p
    assert not (out / f"frames/frame_{n + 1:06d}.png").exists()
    mp4 = (out / "preview.mp4").read_bytes()
    assert mp4[4:8] == b"ftyp" and b"avc1" in mp4 and b"mp4a" in mp4   # H.264 video + AAC audio
    # the preview carries the job's provenance (container metadata).  Not its watermark:
    # this random model's overlay (huge ellipses) covers the frames in the composite
    job = json.loads((out / "provenance.json").read_text())
    v = subprocess.run([WORKER_PYTHON, "-s", "-m", "core", "verify", str(out / "preview.mp4")], cwd=ROOT,
                       capture_output=True, text=True)
    assert f"job hash {job['job_hash']};" in v.stdout and "trainedAlgorithmicMedia" in v.stdout, v.stdout + v.stderr
    assert v.returncode in (0, 1), v.stderr
    # the saved scene: 25 fps, strips as long as the sound, paths relative to the .blend
    bpy.ops.wm.open_mainfile(filepath=str(out / "scene.blend"))
    scene = bpy.context.scene
    assert (scene.render.fps, scene.render.fps_base) == (25, 1.0)
    sound = [s for s in _all(scene) if s.type == "SOUND"][0]
    f, o = generated(scene, "frames")[0], generated(scene, "overlay")[0]
    assert f.frame_final_duration == o.frame_final_duration == sound.frame_final_duration == n
    assert f.frame_start == sound.frame_start and (f.channel, o.channel) == (2, 3)
    assert f.directory.startswith("//")
    assert (f.transform.scale_x, o.transform.scale_x) == (1.0, 1.0)     # fitted to the 64 x 64 render
    # the preview shows the frames under their overlay (it showed a 17x close-up once)
    check = ("import av, numpy as np, OpenImageIO as oiio, sys\n"
             "v = next(av.open(sys.argv[1]).decode(video=0)).to_ndarray(format='rgb24').astype(float)\n"
             "f = oiio.ImageBuf(sys.argv[2]).get_pixels(oiio.FLOAT)[..., :3]\n"
             "o = oiio.ImageBuf(sys.argv[3]).get_pixels(oiio.FLOAT)\n"
             "c = (f * (1 - o[..., 3:]) + o[..., :3] * o[..., 3:]) * 255\n"
             "print(np.abs(v[:c.shape[0], :c.shape[1]] - c).mean())\n")
    d = subprocess.run([WORKER_PYTHON, "-s", "-c", check, str(out / "preview.mp4"),
                        str(out / "frames/frame_000001.png"), str(out / "overlay/frame_000001.png")],
                       capture_output=True, text=True)
    # H.264 4:2:0 at 64 px: about 16; the close-up was about 90
    assert d.returncode == 0 and float(d.stdout) < 30, d.stdout + d.stderr
    assert os.path.isfile(bpy.path.abspath(os.path.join(f.directory, f.elements[-1].filename)))
    # a failure is one line and a non-zero exit
    bad = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "generate.py"),
                          "--audio", str(tmp_path / "missing.wav"), "--image", media["png"],
                          "--out", str(tmp_path / "x")], env=env, capture_output=True, text=True)
    assert bad.returncode != 0
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and "missing.wav" in lines[0]


def _bad_case(kind, tmp_path, tiny_model):
    """(attribute owner, attribute, bad value, text the message must name)."""
    if kind == "sound-file-missing":
        return "sound", "filepath", str(tmp_path / "gone.wav"), "gone.wav"
    if kind == "sound-not-audio":
        p = tmp_path / "notes.wav"
        p.write_text("these are my notes, not audio")
        return "sound", "filepath", str(p), "notes.wav"
    if kind == "model-truncated":
        p = tmp_path / "half.safetensors"
        with open(tiny_model, "rb") as f:
            data = f.read()
        p.write_bytes(data[: len(data) // 2])
        return "settings", "model_path", str(p), "half.safetensors"
    if kind == "model-pickle":
        p = tmp_path / "weights.pth"
        p.write_bytes(b"\x80\x04\x95 pickle payload")
        return "settings", "model_path", str(p), "weights.pth"
    if kind == "output-under-a-file":
        f = tmp_path / "a_file"
        f.write_text("x")
        return "settings", "output_dir", str(f / "out"), "a_file"
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["sound-file-missing", "sound-not-audio", "model-truncated",
                                  "model-pickle", "output-under-a-file"])
def test_operator_refuses_bad_input_and_keeps_everything(job24, tmp_path, tiny_model, kind):
    """Issue 7 through the operator: one line, CANCELLED (RuntimeError from bpy.ops in
    background mode), no strip added or changed, the previous result untouched."""
    scene = _scene(job24)
    before = sorted((s.name, s.channel, s.frame_final_start, s.frame_final_end, s.get("angie_job"))
                    for s in _all(scene))
    counts = _counts(job24["out"], "png")
    owner, attr, value, named = _bad_case(kind, tmp_path, tiny_model)
    strips = {s.name: s for s in _all(scene)}
    target = strips[job24["sound"]].sound if owner == "sound" else scene.angie
    good = getattr(target, attr)
    setattr(target, attr, value)
    try:
        with pytest.raises(RuntimeError) as err:
            bpy.ops.angie.generate()
    finally:
        setattr(target, attr, good)
    msg = str(err.value).strip()
    assert named in msg and "Traceback" not in msg, msg
    assert len(msg.splitlines()) == 1, msg
    scene = _scene(job24)
    assert sorted((s.name, s.channel, s.frame_final_start, s.frame_final_end, s.get("angie_job"))
                  for s in _all(scene)) == before
    assert _counts(job24["out"], "png") == counts
