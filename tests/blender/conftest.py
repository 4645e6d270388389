"""Fixtures of the Blender-side tests.  Importing ``angie_bpy`` first redirects Blender's
user folders to a temporary folder, imports the real bpy module and installs the
built extension zip into it (see angie_bpy.py)."""
import os
import subprocess

import pytest

from angie_bpy import ROOT, SECONDS, WORKER_PYTHON, bpy, reset_blender, write_png, write_wav


@pytest.fixture
def fresh():
    reset_blender()
    yield bpy.context.scene


@pytest.fixture(scope="session")
def media(tmp_path_factory):
    d = tmp_path_factory.mktemp("media")
    return {"wav": write_wav(str(d / "speech.wav"), SECONDS), "png": write_png(str(d / "speaker.png")),
            "dir": str(d)}


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A randomly initialised tiny model (enough to exercise the whole pipeline)."""
    path = str(tmp_path_factory.mktemp("model") / "tiny.safetensors")
    proc = subprocess.run([WORKER_PYTHON, "-s", "-m", "core", "init-model", "--config", "tiny",
                           "--out", path, "--seed", "0"], cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0 or not os.path.isfile(path):
        pytest.fail(f"core init-model failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return path
