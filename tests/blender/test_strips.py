"""Strip placement on a real scene with a real sound strip, from a job folder written
here (the worker's output layout), so the placement rules are tested without it."""
import os

import bpy
import helpers
import numpy as np
import pytest

from angie_bpy import SECONDS, addon_module, generated, needs_audio, new_scene

pytestmark = needs_audio


def job_folder(path, n, fmt="png", overlay=True, size=16):
    for sub in (["frames", "overlay"] if overlay else ["frames"]):
        os.makedirs(os.path.join(path, sub), exist_ok=True)
        ch = 4 if sub == "overlay" else 3
        for i in range(n):
            f = os.path.join(path, sub, f"frame_{i + 1:06d}.{fmt}")
            helpers.write_image(f, np.full((size, size, ch), 0.5, np.float32), "uint8" if fmt == "png" else "half")
    return path


def color_strip(collection, name, channel, start, end):
    """A user's colour strip over [start, end) (5.0 takes a length, 4.x a frame_end)."""
    try:
        return collection.new_effect(name, "COLOR", channel, start, length=end - start)
    except TypeError:
        return collection.new_effect(name, "COLOR", channel, start, frame_end=end)


def insert(scene, sound, folder, fmt="png"):
    strips = addon_module("operators.strips")
    return strips.insert_result(scene, sound, folder, folder, fmt, "job-test")


@pytest.mark.parametrize("fps", [24, 25, 30, 60, 29.97])
def test_placement_matches_the_sound_at_every_rate(fresh, media, tmp_path, fps):
    compat = addon_module("addon.compat")
    scene, sound = new_scene(fps, media["wav"], frame_start=11, channel=2)
    n = sound.frame_duration
    expect = SECONDS * (30 / 1.001 if fps == 29.97 else fps)
    assert expect <= n < expect + 1
    frames, overlay = insert(scene, sound, job_folder(str(tmp_path / "job"), n))
    assert isinstance(frames, compat.IMAGE_STRIP_CLASS) and isinstance(overlay, compat.IMAGE_STRIP_CLASS)
    assert (frames.channel, overlay.channel) == (3, 4)
    assert frames.frame_start == overlay.frame_start == 11
    assert frames.frame_final_duration == overlay.frame_final_duration == sound.frame_final_duration
    assert frames.frame_final_end == sound.frame_final_end
    assert overlay.blend_type == "ALPHA_OVER"
    assert frames["angie_role"] == "frames" and overlay["angie_role"] == "overlay"


def test_free_channels_trims_and_colour_spaces(fresh, media, tmp_path):
    compat = addon_module("addon.compat")
    scene, sound = new_scene(25, media["wav"])
    top = compat.top_strips(scene.sequence_editor)
    blocker = color_strip(top, "user colour", 2, 10, 20)
    far = color_strip(top, "far away", 3, 500, 520)
    sound.frame_offset_start = 5
    sound.frame_offset_end = 3
    folder = job_folder(str(tmp_path / "exr"), sound.frame_duration, fmt="exr")
    frames, overlay = insert(scene, sound, folder, "exr")
    assert (frames.channel, overlay.channel) == (3, 4)     # channel 2 is busy over the sound
    assert frames.frame_final_start == sound.frame_final_start
    assert frames.frame_final_end == sound.frame_final_end
    assert frames.colorspace_settings.name == compat.colorspace_linear() == "Linear Rec.709"
    assert frames.alpha_mode == overlay.alpha_mode == "PREMUL"
    assert blocker.channel == 2 and far.channel == 3 and far.frame_final_start == 500
    png = job_folder(str(tmp_path / "png"), sound.frame_duration)
    frames, overlay = insert(scene, sound, png, "png")
    assert frames.colorspace_settings.name == "sRGB" and frames.alpha_mode == "STRAIGHT"
    assert len(generated(scene)) == 2


def test_regenerate_keeps_channels_edits_and_user_strips(fresh, media, tmp_path):
    compat = addon_module("addon.compat")
    scene, sound = new_scene(25, media["wav"])
    top = compat.top_strips(scene.sequence_editor)
    folder = job_folder(str(tmp_path / "a"), sound.frame_duration)
    frames, overlay = insert(scene, sound, folder)
    frames.channel, overlay.channel = 7, 8
    frames.transform.offset_x = 12.0
    user = color_strip(top, "title", 3, 1, 30)
    sound.volume = 0.5
    frames, overlay = insert(scene, sound, folder)
    assert len(generated(scene)) == 2
    assert (frames.channel, overlay.channel) == (7, 8)
    assert frames.transform.offset_x == 12.0
    assert user.name == "title" and user.channel == 3 and user.frame_final_end == 30
    assert sound.volume == 0.5
    # a second sound strip gets its own strips; removing one's leaves the other's
    other = top.new_sound("other", media["wav"], 1, 200)
    insert(scene, other, job_folder(str(tmp_path / "b"), other.frame_duration, overlay=False))
    assert len(generated(scene)) == 3
    strips = addon_module("operators.strips")
    assert strips.remove_generated(scene, sound["angie_id"]) == 2
    assert [s.name for s in generated(scene)] == ["other gestures"]
    assert "title" in compat.all_strips(scene.sequence_editor)


def test_no_room_is_a_clear_error(fresh, media, tmp_path):
    compat = addon_module("addon.compat")
    strips = addon_module("operators.strips")
    scene, sound = new_scene(25, media["wav"], channel=127)
    folder = job_folder(str(tmp_path / "a"), sound.frame_duration)
    with pytest.raises(strips.PlacementError, match="free channel"):
        insert(scene, sound, folder)
    assert len(compat.all_strips(scene.sequence_editor)) == 1
    bpy.context.scene.sequence_editor.active_strip = sound


def test_relative_output_folder_is_stored_relative(fresh, media, tmp_path):
    bpy.ops.wm.save_as_mainfile(filepath=str(tmp_path / "edit.blend"))
    scene, sound = new_scene(25, media["wav"])
    folder = job_folder(str(tmp_path / "angie" / "speech"), sound.frame_duration)
    strips = addon_module("operators.strips")
    frames, overlay = strips.insert_result(scene, sound, folder, "//angie/speech", "png", "j")
    assert frames.directory == "//angie/speech/frames/"
    assert overlay.directory == "//angie/speech/overlay/"
    assert frames["angie_dir"] == "//angie/speech"
    assert os.path.isfile(bpy.path.abspath(frames.directory + frames.elements[0].filename))
