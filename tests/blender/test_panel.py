"""Greying out with reasons, compat, overlay geometry, the dependency installer's plan.
None of these run the worker."""
import math
import os
import sys

import bpy
import pytest

from angie_bpy import (PKG, WORKER_PYTHON, addon_module, configure, needs_audio, new_scene,
                      set_worker_python, write_png)


def _reasons():
    return addon_module("addon.checks").blockers(bpy.context)


def _has(reasons, text):
    return any(text in r for r in reasons)


@needs_audio
def test_reasons_no_sound_missing_model_missing_dependencies(fresh, media, tmp_path):
    set_worker_python(None)             # private environment, not installed
    r = _reasons()
    assert not _has(r, "Model missing")  # the default is the shipped sample model
    bpy.context.scene.angie.model_path = str(tmp_path / "missing.safetensors")
    r = _reasons()
    assert _has(r, "No sound strip selected")
    assert _has(r, "Choose a reference image")
    assert _has(r, "Model missing")
    assert _has(r, "Dependencies not installed")
    assert all("\n" not in x for x in r)

    scene, sound = new_scene(25, media["wav"])
    configure(scene, media["png"], str(tmp_path / "nope.safetensors"), str(tmp_path / "out"))
    r = _reasons()
    assert not _has(r, "No sound strip")
    assert _has(r, "nope.safetensors") and _has(r, "Model missing")
    set_worker_python(str(tmp_path / "no-python"))
    assert _has(_reasons(), "does not exist")
    set_worker_python(WORKER_PYTHON)
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"x")
    scene.angie.model_path = str(model)
    assert _reasons() == []
    # the operator refuses with the same one-line reason and leaves the scene as it was
    scene.angie.image_path = str(tmp_path)            # a folder, not a picture
    n = len(scene.sequence_editor.strips_all if hasattr(scene.sequence_editor, "strips_all")
            else scene.sequence_editor.sequences_all)
    with pytest.raises(RuntimeError, match="is a folder"):
        bpy.ops.angie.generate()
    compat = addon_module("addon.compat")
    assert len(compat.all_strips(scene.sequence_editor)) == n


@needs_audio
def test_reasons_relative_output_in_unsaved_file_and_pickle_model(fresh, media, tmp_path):
    scene, sound = new_scene(25, media["wav"])
    pt = tmp_path / "model.pt"
    pt.write_bytes(b"\x80\x04")
    configure(scene, media["png"], str(pt), "//angie/")
    r = _reasons()
    assert _has(r, "not saved yet")
    assert _has(r, "pickle")
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "edit.blend"))
    checks = addon_module("addon.checks")
    scene = bpy.context.scene
    scene.angie.use_strip_subfolder = True
    abs_dir, shown, why = checks.resolve_output(scene, scene.angie, "Dialogue: take/1")
    assert why == ""
    assert abs_dir == os.path.join(str(tmp_path), "angie", "Dialogue_ take_1")
    assert shown.startswith("//angie/")


def test_compat_helpers(fresh):
    compat = addon_module("addon.compat")
    scene = bpy.context.scene
    for fps, (n, base) in {24: (24, 1.0), 25: (25, 1.0), 29.97: (30, 1.001), 60: (60, 1.0),
                           23.976: (24, 1.001)}.items():
        compat.set_scene_fps(scene, fps)
        assert (scene.render.fps, scene.render.fps_base) == (n, pytest.approx(base))
    compat.set_scene_fps(scene, 29.97)
    assert float(compat.fps_text(scene)) == pytest.approx(30 / 1.001, rel=1e-6)
    assert len(compat.fps_text(scene).replace(".", "")) <= 10
    names = {i.identifier for i in
             bpy.types.ColorManagedInputColorspaceSettings.bl_rna.properties["name"].enum_items}
    assert compat.colorspace_linear() in names and compat.colorspace_srgb() in names
    ed = scene.sequence_editor_create()
    assert len(compat.top_strips(ed)) == 0
    assert compat.IMAGE_STRIP_CLASS.__name__ in ("ImageStrip", "ImageSequence")
    compat.set_movie_output(scene.render.image_settings)
    assert scene.render.image_settings.file_format == "FFMPEG"
    assert compat.sequencer_scene(bpy.context) == scene
    assert compat.is_render_running() is False


def test_overlay_geometry():
    ov = addon_module("addon.overlay")
    pts = ov.ellipse_points((10.0, 20.0), [[16.0, 0.0], [0.0, 4.0]], segments=4)
    assert pts[0] == pytest.approx((14.0, 20.0))          # 1 sigma along x = 4 px
    assert pts[1] == pytest.approx((10.0, 22.0))          # along y = 2 px
    rot = ov.ellipse_points((0.0, 0.0), [[5.0, 3.0], [3.0, 5.0]], segments=8)
    r = [math.hypot(x, y) for x, y in rot]
    assert max(r) == pytest.approx(math.sqrt(8.0)) and min(r) == pytest.approx(math.sqrt(2.0))
    assert ov.ellipse_points((0, 0), [[1, 2], [2, 1]]) == []            # not positive definite
    ident = {"offset": (0, 0), "scale": (1, 1), "rotation": 0.0, "origin": (0.5, 0.5),
             "flip": (False, False)}
    # pixel centre (c + 0.5, r + 0.5) of a W x H image -> (c + 0.5 - W/2, H/2 - (r + 0.5))
    assert ov.image_to_view([(0.5, 0.5)], 64, 48, ident)[0] == pytest.approx((-31.5, 23.5))
    xf = dict(ident, offset=(100, -50), scale=(2, 3))
    assert ov.image_to_view([(32.5, 24.5)], 64, 48, xf)[0] == pytest.approx((101.0, -51.5))
    xf = dict(ident, rotation=math.pi / 2)
    assert ov.image_to_view([(42.0, 24.0)], 64, 48, xf)[0] == pytest.approx((0.0, 10.0))
    xf = dict(ident, flip=(True, False))
    assert ov.image_to_view([(0.0, 24.0)], 64, 48, xf)[0] == pytest.approx((32.0, 0.0))


def test_overlay_callback_is_silent_in_background(fresh):
    ov = addon_module("addon.overlay")
    bpy.context.scene.angie.live_overlay = True
    assert bpy.app.background
    ov.draw_callback()                     # must neither draw nor raise
    assert ov._shader is None              # shaders are made lazily, only when drawing


def test_overlay_regions_cache(tmp_path):
    ov = addon_module("addon.overlay")
    p = tmp_path / "regions.json"
    head = '"format": "angie-regions", "version": 1, "fps": 25, "n_frames": 1, "width": 8, "height": 8, ' \
        '"num_regions": 1'
    p.write_text('{' + head + ', "frames": [{"mu": [[1, 2]], "cov": [[[1, 0], [0, 1]]]}]}')
    a = ov.load_regions(str(p))
    assert a is not None and ov.load_regions(str(p)) is a
    st = os.stat(p)
    p.write_text('{' + head + ', "frames": []}')
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert ov.load_regions(str(p))["frames"] == []
    p.write_text("not json")
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns + 2 * 10**9))
    assert ov.load_regions(str(p)) is None


def test_install_refuses_without_online_access(fresh):
    set_worker_python(None)
    assert bpy.app.online_access is False          # the bpy module runs offline
    with pytest.raises(RuntimeError, match="Online access is disabled"):
        bpy.ops.angie.install_dependencies()
    assert not os.path.exists(os.path.join(addon_module("addon.env").private_env_dir(), "bin"))


def test_install_plan_is_private_and_pinned(fresh):
    env = addon_module("addon.env")
    install = addon_module("operators.install")
    set_worker_python(None)
    prefs = bpy.context.preferences.addons[PKG].preferences
    prefs.torch_variant = "CPU"
    steps = install.plan_for(prefs)
    env_dir = env.private_env_dir()
    user = os.environ["BLENDER_USER_RESOURCES"]
    assert os.path.commonpath([env_dir, user]) == user
    assert env_dir.endswith(os.path.join("angie", "env"))
    labels = [s[0] for s in steps]
    argvs = [s[1] for s in steps]
    assert argvs[0][:4] == [sys.executable, "-s", "-m", "venv"] and argvs[0][-1] == env_dir
    py = env.venv_python(env_dir)
    pins = env.read_requirements(env.ADDON_DIR, "core")
    assert any(p.startswith("torch==") for p in pins)
    torch_step = next(a for lbl, a in steps if "torch" in lbl)
    assert torch_step[:5] == [py, "-s", "-m", "pip", "install"]
    i = torch_step.index("--index-url")
    assert torch_step[i + 1] == "https://download.pytorch.org/whl/cpu"
    assert [p for p in pins if p.startswith("torch")] == [a for a in torch_step if a.startswith("torch")]
    rest = next(a for lbl, a in steps if "other" in lbl)
    assert set(pins) - {p for p in pins if p.startswith("torch")} <= set(rest)
    site = [p for p in sys.path if p.endswith("site-packages")]
    for a in argvs[1:]:
        assert a[0] == py and a[1] == "-s"                     # only the private env's python
        assert "--user" not in a and "--target" not in a and not any(s in a for s in site)
    assert labels[-1].startswith("Checking")
    assert not any("mediapipe" in a for a in rest)          # MediaPipe only when asked for
    prefs.install_pose = True
    try:
        rest = next(a for lbl, a in install.plan_for(prefs) if "other" in lbl)
        assert env.read_requirements(env.ADDON_DIR, "pose") == ["mediapipe==0.10.21"]
        assert "mediapipe==0.10.21" in rest
        assert rest[rest.index("--only-binary") + 1] == "av,mediapipe"   # never built from source
    finally:
        prefs.install_pose = False
    prefs.torch_variant = "CU128"
    t = next(a for lbl, a in install.plan_for(prefs) if "torch" in lbl)
    assert "https://download.pytorch.org/whl/cu128" in t
    ienv = env.install_environ()
    assert ienv["PYTHONNOUSERSITE"] == "1" and "PIP_TARGET" not in ienv


def test_check_environment_status_line(fresh, capsys):
    set_worker_python(WORKER_PYTHON)
    env = addon_module("addon.env")
    env.forget_status()
    assert bpy.ops.angie.check_dependencies() == {"FINISHED"}
    st = env.peek_status(WORKER_PYTHON)
    assert st["state"] == "ok"
    assert st["info"]["torch"] and st["info"]["location"]
    assert st["message"].startswith("torch ")
    # the test worker (core's venv) has no MediaPipe: reported as such, not as an error
    assert "mediapipe" in st["info"] and st["info"]["mediapipe"] is None
    # `blender -c angie env` prints the same status line
    cli = addon_module("operators.cli")
    assert cli.cli_main(["env", "--worker-python", WORKER_PYTHON]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == st["message"]
    set_worker_python("/nonexistent/python")
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.angie.check_dependencies()


def test_remove_and_overlay_operators_without_generated_strips(fresh, tmp_path):
    assert bpy.ops.angie.remove_generated.poll() is False
    assert bpy.ops.angie.toggle_overlay() == {"FINISHED"}
    assert bpy.context.scene.angie.show_overlay is False
    with pytest.raises(RuntimeError):
        bpy.ops.angie.open_output_folder()
    write_png(str(tmp_path / "x.png"))


def test_worker_gets_precision_auto_by_default(fresh, tmp_path):
    """The add-on leaves the precision to the worker's hardware check unless told."""
    checks = addon_module("addon.checks")
    s = bpy.context.scene.angie
    assert s.precision == "AUTO"
    opts = checks.worker_options(s, str(tmp_path / "m.safetensors"))
    assert opts[opts.index("--precision") + 1] == "auto"
    s.precision = "FP32"
    opts = checks.worker_options(s, str(tmp_path / "m.safetensors"))
    assert opts[opts.index("--precision") + 1] == "fp32"
