"""Helpers of the Blender-side tests (conftest.py imports this first).

The real bpy module, and the built extension zip installed the way a user installs it
(Preferences > Get Extensions > Install from Disk), never a sys.path import of the
source tree.

Environment:
  ANGIE_EXTENSION_ZIP   the built zip (make extension); default dist/angie-<version>.zip
  ANGIE_WORKER_PYTHON   python of the worker environment (.venv-core/bin/python)

Blender's user folders point at a temporary folder BEFORE bpy is imported, so the
tests never see or change the user's own configuration.
"""
from __future__ import annotations

import atexit
import importlib
import os
import shutil
import tempfile
import tomllib

import helpers
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_USER = tempfile.mkdtemp(prefix="angie-bpy-user-")
os.environ["BLENDER_USER_RESOURCES"] = _USER
os.environ["HOME"] = _USER
atexit.register(shutil.rmtree, _USER, True)

import bpy  # noqa: E402  (after the user folders are redirected)
import addon_utils  # noqa: E402

PKG = "bl_ext.user_default.angie"
SECONDS = 2.0          # the test speech: frames = ceil(2 s * fps) -> 48, 50, 60 at 24, 25, 30


def _default_zip() -> str:
    with open(os.path.join(ROOT, "blender_manifest.toml"), "rb") as f:
        m = tomllib.load(f)
    return os.path.join(ROOT, "dist", f"{m['id']}-{m['version']}.zip")


ZIP = os.environ.get("ANGIE_EXTENSION_ZIP") or _default_zip()
WORKER_PYTHON = os.environ.get("ANGIE_WORKER_PYTHON") or os.path.join(ROOT, ".venv-core", "bin",
                                                                      "python")
HAS_AUDIO = bpy.app.build_options.audaspace if hasattr(bpy.app.build_options, "audaspace") else True


def _install():
    if not os.path.isfile(ZIP):
        pytest.exit(f"extension zip {ZIP} not found: run `make extension` (or set ANGIE_EXTENSION_ZIP)",
                    returncode=2)
    bpy.ops.extensions.package_install_files(filepath=ZIP, repo="user_default",
                                             enable_on_install=True)
    if PKG not in bpy.context.preferences.addons:
        pytest.exit(f"installing {ZIP} did not enable {PKG}", returncode=2)


_install()


def addon_module(sub: str = ""):
    return importlib.import_module(PKG + ("." + sub if sub else ""))


def ensure_enabled():
    if PKG not in bpy.context.preferences.addons:
        addon_utils.enable(PKG, default_set=True)


def set_worker_python(python: str | None = WORKER_PYTHON):
    prefs = bpy.context.preferences.addons[PKG].preferences
    if python:
        prefs.env_mode = "EXISTING"
        prefs.python_path = python
    else:
        prefs.env_mode = "PRIVATE"
        prefs.python_path = ""


def reset_blender():
    """Fresh data, add-on still enabled (read_homefile keeps add-ons)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    ensure_enabled()
    set_worker_python()
    addon_module("addon.state").job.reset()


# --------------------------------------------------------------------------- media
def write_wav(path: str, seconds: float = 2.5, rate: int = 16000) -> str:
    """A real mono 16-bit wav of speech-like sound."""
    return helpers.write_wav(path, helpers.speechlike(seconds, rate), rate)


def write_png(path: str, size: int = 96) -> str:
    """A real RGB PNG written with OpenImageIO: a figure on a light background."""
    return helpers.write_image(path, helpers.speaker_picture(size))


def read_image(path: str):
    import numpy as np
    import OpenImageIO as oiio
    buf = oiio.ImageBuf(path)
    return np.asarray(buf.get_pixels(oiio.FLOAT))


def new_scene(fps: float = 25.0, wav: str | None = None, frame_start: int = 1, channel: int = 1):
    """The current (fresh) scene at ``fps`` with a sound strip of ``wav``."""
    compat = addon_module("addon.compat")
    scene = bpy.context.scene
    compat.set_scene_fps(scene, fps)
    ed = scene.sequence_editor_create()
    sound = None
    if wav:
        sound = compat.top_strips(ed).new_sound("speech", wav, channel, frame_start)
    return scene, sound


def configure(scene, image: str, model: str, out: str, fmt: str = "PNG", overlay: bool = True):
    s = scene.angie
    s.image_source = "FILE"
    s.image_path = image
    s.model_path = model
    s.output_dir = out
    s.use_strip_subfolder = False
    s.output_format = fmt
    s.overlay = overlay
    return s


def generated(scene, role=None):
    return addon_module("addon.properties").generated_strips(scene, role=role)


needs_audio = pytest.mark.skipif(not HAS_AUDIO, reason="this bpy build has no Audaspace (sound strips)")
