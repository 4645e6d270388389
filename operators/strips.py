"""Placing a finished job's frames in the sequencer (main thread only).

The image-sequence strip goes into the first channel above the sound strip that is
free over the sound's range, the overlay strip (RGBA, ALPHA_OVER) into the channel
above it; both start where the sound's content starts, last as many frames as the
sound at the scene's rate, and copy its trims, so frame n of the sequence is shown
with the audio of time n / fps.  Generated strips carry custom properties (source,
role, job, folder, format): regenerating removes exactly those of the same sound
strip and reuses their channels and transforms when they are still free; user strips
are never touched.
"""
from __future__ import annotations

import os
import re
import uuid

import bpy

from ..addon import compat
from ..addon.properties import (TAG_DIR, TAG_FORMAT, TAG_JOB, TAG_ROLE, TAG_SOUND_ID, TAG_SOURCE,
                                generated_strips)

MAX_CHANNEL = 128
_FRAME_RE = re.compile(r"^frame_(\d+)\.(png|exr)$", re.IGNORECASE)


class PlacementError(Exception):
    """One line for the user."""


def sequence_files(folder: str, fmt: str) -> list[str]:
    """File names frame_NNNNNN.<fmt> in ``folder``, in frame order."""
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    found = []
    for n in names:
        m = _FRAME_RE.match(n)
        if m and m.group(2).lower() == fmt:
            found.append((int(m.group(1)), n))
    return [n for _i, n in sorted(found)]


def is_source(strip) -> bool:
    """A strip a job can be driven by: a sound strip (speech) or a movie strip (a video)."""
    return compat.is_sound(strip) or compat.is_movie(strip)


def sound_id(ed, sound) -> str:
    """The sound strip's id (made on first use).  A duplicated sound strip carries its
    original's id: it gets a new one, the original keeps its own."""
    sid = sound.get(TAG_SOUND_ID)
    if sid:
        others = [s for s in compat.all_strips(ed)
                  if s != sound and is_source(s) and s.get(TAG_SOUND_ID) == sid]
        owns = any(g.get(TAG_SOURCE) == sid and g.get("angie_sound_name") == sound.name
                   for g in compat.all_strips(ed) if g.get(TAG_JOB) is not None)
        if not others or owns:
            return str(sid)
    sid = uuid.uuid4().hex[:12]
    sound[TAG_SOUND_ID] = sid
    return sid


def find_sound(ed, name: str, sid: str = ""):
    """The job's source strip (sound or movie) by name, else by its id (renamed)."""
    s = compat.get_strip(ed, name)
    if is_source(s):
        return s
    if sid:
        for s in compat.all_strips(ed):
            if is_source(s) and s.get(TAG_SOUND_ID) == sid:
                return s
    return None


def _busy(collection, channel: int, start: int, end: int, ignore) -> bool:
    for s in collection:
        if s.channel != channel or s in ignore:
            continue
        if s.frame_final_start < end and s.frame_final_end > start:
            return True
    return False


def pick_channels(collection, first: int, count: int, start: int, end: int, ignore=(),
                  preferred: list[int] | None = None) -> list[int]:
    """``count`` consecutive channels from ``first`` up, free over [start, end)."""
    ignore = list(ignore)
    if preferred and len(preferred) == count and all(
            first <= c <= MAX_CHANNEL and not _busy(collection, c, start, end, ignore)
            for c in preferred) and len(set(preferred)) == count:
        return list(preferred)
    for c in range(max(1, first), MAX_CHANNEL - count + 2):
        if all(not _busy(collection, c + i, start, end, ignore) for i in range(count)):
            return [c + i for i in range(count)]
    raise PlacementError(f"No {count} free channel(s) above channel {first - 1} over frames "
                         f"{start}-{end - 1}; make room in the sequencer")


def remove_generated(scene, source: str | None = None) -> int:
    """Remove generated strips (of one sound strip's id, or all); returns how many."""
    ed = scene.sequence_editor
    if ed is None:
        return 0
    doomed = generated_strips(scene, source=source)
    n = 0
    for s in doomed:
        compat.parent_collection(ed, s).remove(s)
        n += 1
    return n


def _directory(abs_dir: str, given: str, sub: str) -> str:
    if given.startswith("//") and bpy.data.filepath:
        return bpy.path.relpath(os.path.join(abs_dir, sub)).rstrip("/\\") + "/"
    return os.path.join(abs_dir, sub) + os.sep


def _keep(strip) -> dict:
    t = strip.transform
    return {"channel": strip.channel, "offset": (t.offset_x, t.offset_y),
            "scale": (t.scale_x, t.scale_y), "rotation": t.rotation,
            "blend_alpha": strip.blend_alpha, "mute": strip.mute}


def insert_result(scene, sound, abs_dir: str, given_dir: str, fmt: str, job_id: str,
                  show_overlay: bool = True) -> tuple:
    """Insert (frames strip, overlay strip or None) for a finished job in ``abs_dir``."""
    ed = scene.sequence_editor
    if ed is None:
        raise PlacementError("The scene has no sequencer any more")
    fmt = fmt.lower()
    frames = sequence_files(os.path.join(abs_dir, "frames"), fmt)
    if not frames:
        raise PlacementError(f"The job wrote no {fmt} frames in '{abs_dir}'")
    overlay = sequence_files(os.path.join(abs_dir, "overlay"), fmt)
    if overlay and len(overlay) != len(frames):
        overlay = overlay[:len(frames)] if len(overlay) > len(frames) else []

    collection = compat.parent_collection(ed, sound)
    sid = sound_id(ed, sound)
    old = generated_strips(scene, source=sid)
    kept = {s.get(TAG_ROLE): _keep(s) for s in old}
    start = int(round(sound.frame_start))
    vis_start, vis_end = int(sound.frame_final_start), int(sound.frame_final_end)
    count = 2 if overlay else 1
    preferred = None
    if "frames" in kept:
        pc = kept["frames"]["channel"]
        preferred = [pc, kept["overlay"]["channel"] if "overlay" in kept else pc + 1][:count]
    channels = pick_channels(collection, sound.channel + 1, count, vis_start, vis_end,
                             ignore=old, preferred=preferred)

    # everything is checked: from here on the API calls do not fail on user data
    remove_generated(scene, sid)
    made = []
    for role, files, channel in (("frames", frames, channels[0]),
                                 ("overlay", overlay, channels[1] if overlay else None)):
        if not files:
            continue
        folder = os.path.join(abs_dir, role)
        name = f"{sound.name} {'gestures' if role == 'frames' else 'regions'}"
        strip = compat.new_image_strip(collection, name, folder, files, channel, start)
        strip.directory = _directory(abs_dir, given_dir, role)
        if fmt == "exr":
            strip.colorspace_settings.name = compat.colorspace_linear()
            strip.alpha_mode = "PREMUL"
        else:
            strip.colorspace_settings.name = compat.colorspace_srgb()
            strip.alpha_mode = "STRAIGHT"
        strip.blend_type = "ALPHA_OVER"
        if sound.frame_offset_start:
            strip.frame_offset_start = sound.frame_offset_start
        if sound.frame_offset_end:
            strip.frame_offset_end = sound.frame_offset_end
        k = kept.get(role)
        if k is not None:
            t = strip.transform
            t.offset_x, t.offset_y = k["offset"]
            t.scale_x, t.scale_y = k["scale"]
            t.rotation = k["rotation"]
            strip.blend_alpha = k["blend_alpha"]
        if role == "overlay":
            strip.mute = not show_overlay
        elif k is not None:
            strip.mute = k["mute"]
        strip[TAG_SOURCE] = sid
        strip[TAG_ROLE] = role
        strip[TAG_JOB] = job_id
        strip[TAG_DIR] = given_dir
        strip[TAG_FORMAT] = fmt
        strip["angie_sound_name"] = sound.name
        made.append(strip)
    return made[0], (made[1] if len(made) > 1 else None)
