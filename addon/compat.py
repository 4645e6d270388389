"""The one module that knows how Blender 4.2 LTS, 4.5 LTS and 5.0 differ.

Everything else in the add-on calls these helpers instead of touching an API that
moved between versions (see ../shared/BLENDER_FACTS.md):

* top-level strips: ``SequenceEditor.sequences`` (4.2) -> ``strips`` (4.4+, only name
  in 5.0); all strips: ``sequences_all`` -> ``strips_all``; meta children likewise;
* strip classes: ``ImageSequence``/``SoundSequence`` (4.2) -> ``ImageStrip``/``SoundStrip``;
* context: ``active_sequence_strip``/``selected_sequences`` (4.x) -> ``active_strip``/
  ``selected_strips`` (5.0), and 5.0's ``context.sequencer_scene``;
* image format settings: 5.0 needs ``media_type = 'VIDEO'`` before ``'FFMPEG'``;
* colour-space names of the bundled OpenColorIO configuration.

Test API differences with ``hasattr``: an empty collection is falsy.
"""
from __future__ import annotations

import bpy

VERSION = bpy.app.version


# --------------------------------------------------------------------------- properties
# 4.5 added a flag that a path property may hold a '//' (blend-relative) path; without
# it 4.5+ warns when one is set.  4.2 has no such flag (and no warning).
PATH_OPTIONS = {"PATH_SUPPORTS_BLEND_RELATIVE"} if VERSION >= (4, 5, 0) else set()


# --------------------------------------------------------------------------- scenes
def sequencer_scene(context=None):
    """The scene whose strips the sequencer shows.

    5.0 shows ``context.sequencer_scene`` (the workspace's sequencer scene, None in a
    fresh file); earlier versions show the window's scene.  Falls back to
    ``context.scene``."""
    context = context or bpy.context
    scene = getattr(context, "sequencer_scene", None)
    if scene is None:
        scene = getattr(context, "scene", None)
    return scene


def scene_fps(scene) -> float:
    """Frames per second of a scene as a float (fps / fps_base)."""
    return scene.render.fps / scene.render.fps_base


def fps_text(scene) -> str:
    """The scene rate for the worker's ``--fps``: 10 significant digits."""
    return f"{scene_fps(scene):.10g}"


NTSC_RATES = (23.976, 29.97, 47.952, 59.94, 119.88)


def set_scene_fps(scene, fps: float) -> None:
    """Set fps / fps_base from a float; the NTSC rates become N / 1.001 exactly as
    Blender's own presets write them."""
    fps = float(fps)
    if fps <= 0:
        raise ValueError(f"frame rate must be positive, got {fps:g}")
    for r in NTSC_RATES:
        if abs(fps - r) < 0.005:
            scene.render.fps = int(round(r * 1.001))
            scene.render.fps_base = 1.001
            return
    if abs(fps - round(fps)) < 1e-6:
        scene.render.fps = int(round(fps))
        scene.render.fps_base = 1.0
    else:
        n = max(1, int(round(fps)))
        scene.render.fps = n
        scene.render.fps_base = n / fps


# --------------------------------------------------------------------------- strips
def _attr(obj, new: str, old: str):
    return getattr(obj, new) if hasattr(obj, new) else getattr(obj, old)


def top_strips(ed):
    """Top-level strips collection of a SequenceEditor."""
    return _attr(ed, "strips", "sequences")


def all_strips(ed):
    """Every strip, inside metas too."""
    return _attr(ed, "strips_all", "sequences_all")


def all_strips_prop_name(ed) -> str:
    """Name of the all-strips collection (for ``layout.prop_search``)."""
    return "strips_all" if hasattr(ed, "strips_all") else "sequences_all"


def meta_children(meta):
    return _attr(meta, "strips", "sequences")


def parent_collection(ed, strip):
    """The collection (top level or a meta's) that holds ``strip``."""
    top = top_strips(ed)
    for s in top:
        if s == strip:
            return top
    for s in all_strips(ed):
        if s.type == "META":
            children = meta_children(s)
            for c in children:
                if c == strip:
                    return children
    return top


def get_strip(ed, name: str):
    if ed is None or not name:
        return None
    return all_strips(ed).get(name)


def is_sound(strip) -> bool:
    return strip is not None and strip.type == "SOUND"


def is_image(strip) -> bool:
    return strip is not None and strip.type == "IMAGE"


def is_movie(strip) -> bool:
    return strip is not None and strip.type == "MOVIE"


def selected_movie_strips(scene) -> list:
    """Selected movie strips of the scene, meta strips included (by the strips' own
    selection flag, which every version and background mode have)."""
    ed = scene.sequence_editor if scene else None
    return [s for s in all_strips(ed) if is_movie(s) and s.select] if ed else []


def movie_filepath(strip) -> str:
    """Absolute path of a movie strip's file."""
    return bpy.path.abspath(getattr(strip, "filepath", "") or "")


IMAGE_STRIP_CLASS = getattr(bpy.types, "ImageStrip", None) or bpy.types.ImageSequence
SOUND_STRIP_CLASS = getattr(bpy.types, "SoundStrip", None) or bpy.types.SoundSequence
#: the base class of every strip (4.4 renamed Sequence to Strip): registered properties
#: on it are stored per strip, saved with the .blend and copied with the strip
STRIP_CLASS = getattr(bpy.types, "Strip", None) or bpy.types.Sequence


def active_strip(context=None):
    """The active strip of the sequencer scene (None when there is none)."""
    context = context or bpy.context
    scene = sequencer_scene(context)
    ed = scene.sequence_editor if scene else None
    if ed is not None:
        return ed.active_strip
    for attr in ("active_strip", "active_sequence_strip"):
        if hasattr(context, attr):
            return getattr(context, attr)
    return None


def selected_strips(context=None):
    context = context or bpy.context
    for attr in ("selected_strips", "selected_sequences"):
        value = getattr(context, attr, None)
        if value is not None:
            return list(value)
    scene = sequencer_scene(context)
    ed = scene.sequence_editor if scene else None
    return [s for s in all_strips(ed)] if ed else []


def new_image_strip(collection, name: str, directory: str, files: list[str], channel: int,
                    frame_start: int):
    """An image-sequence strip of ``files`` (names inside ``directory``), fitted to the
    render size (fit_method is keyword-only)."""
    import os
    strip = collection.new_image(name, os.path.join(directory, files[0]), int(channel),
                                 int(frame_start), fit_method="FIT")
    for f in files[1:]:
        strip.elements.append(f)
    return strip


def sound_filepath(strip) -> str:
    """Absolute path of a sound strip's file (a sound strip has no filepath itself)."""
    sound = getattr(strip, "sound", None)
    if sound is None:
        return ""
    return bpy.path.abspath(sound.filepath, library=sound.library)


# --------------------------------------------------------------------------- colour
def _colorspace_names() -> set[str]:
    prop = bpy.types.ColorManagedInputColorspaceSettings.bl_rna.properties["name"]
    return {item.identifier for item in prop.enum_items}


def colorspace_linear() -> str:
    """Scene-linear Rec.709 primaries: 'Linear Rec.709' in 4.x and 5.0 (was 'Linear'
    in 3.x)."""
    names = _colorspace_names()
    for n in ("Linear Rec.709", "scene_linear", "Linear"):
        if n in names:
            return n
    return "Linear Rec.709"


def colorspace_srgb() -> str:
    names = _colorspace_names()
    for n in ("sRGB", "sRGB 2.2"):
        if n in names:
            return n
    return "sRGB"


def set_movie_output(image_settings) -> None:
    """Make image settings write a movie (FFMPEG): 5.0 needs media_type first."""
    if hasattr(image_settings, "media_type"):
        image_settings.media_type = "VIDEO"
    image_settings.file_format = "FFMPEG"


def set_image_output(image_settings, file_format: str) -> None:
    if hasattr(image_settings, "media_type"):
        image_settings.media_type = "IMAGE"
    image_settings.file_format = file_format


# --------------------------------------------------------------------------- jobs
def is_render_running() -> bool:
    """True while a render owns the scene (strips must not be inserted then)."""
    fn = getattr(bpy.app, "is_job_running", None)
    if fn is None:
        return False
    for job in ("RENDER", "RENDER_PREVIEW"):
        try:
            if fn(job):
                return True
        except (ValueError, TypeError):
            pass
    return False


# --------------------------------------------------------------------------- animation
def fcurves_of(id_data):
    """The F-curves of an ID's assigned action, or None.  4.4 put them in a channelbag
    of the action's slot (``action.fcurves`` is gone in 5.0)."""
    adt = getattr(id_data, "animation_data", None)
    act = adt.action if adt is not None else None
    if act is None:
        return None
    if VERSION >= (4, 4, 0):
        from bpy_extras import anim_utils
        slot = getattr(adt, "action_slot", None)
        bag = anim_utils.action_get_channelbag_for_slot(act, slot) if slot is not None else None
        return bag.fcurves if bag is not None else None
    return act.fcurves


def invalidate_strip_cache(strip) -> None:
    """Make the sequencer read a strip's files again (they were replaced on disk)."""
    if hasattr(strip, "invalidate_cache"):
        strip.invalidate_cache("RAW")
