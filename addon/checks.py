"""What a generation needs, and why it cannot run yet.

``gather(context)`` resolves every input of a job (sound strip, audio file, reference
image, model, output folder, worker Python) or returns the reasons it cannot, each one
line a user can act on.  The panel shows the same reasons next to a greyed-out button,
and the operator reports the first one and returns CANCELLED.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field

import bpy

from ..core.checkpoint import peek
from ..core.errors import AngieInputError
from ..core.overlay import palette
from . import compat, env
from .properties import TAG_JOB, TAG_SOURCE, TAG_SOUND_ID


@dataclass
class Inputs:
    scene_name: str
    strip_name: str
    audio: str
    image: str
    image_label: str
    model: str
    out_dir: str                # absolute job folder
    out_dir_given: str          # as the strips should store it ('//...' when relative)
    fmt: str                    # "png" | "exr"
    fps: str                    # the scene rate, 10 significant digits
    frames: int
    python: str
    options: list = field(default_factory=list)   # worker options after the inputs
    packed_audio: str = ""      # extension of a packed sound (written out at job start)
    packed_image: str = ""      # extension of a packed image
    driving: str = ""           # a movie strip's video file: it drives the motion instead of speech


def settings_of(scene):
    return getattr(scene, "angie", None)


# --------------------------------------------------------------------------- sound
def _find_strip(scene, name: str, chosen: str, is_kind):
    """The named strip when it is of the kind, else the active strip when it is (or was
    generated from one), else the only strip of the kind in the scene."""
    ed = scene.sequence_editor if scene else None
    if ed is None:
        return None
    settings = settings_of(scene)
    name = name or (getattr(settings, chosen) if settings else "")
    if name:
        s = compat.get_strip(ed, name)
        return s if is_kind(s) else None
    act = ed.active_strip
    if is_kind(act):
        return act
    if act is not None and act.get(TAG_JOB) is not None:
        src = act.get(TAG_SOURCE)
        for s in compat.all_strips(ed):
            if is_kind(s) and s.get(TAG_SOUND_ID) == src:
                return s
    found = [s for s in compat.all_strips(ed) if is_kind(s)]
    return found[0] if len(found) == 1 else None


def find_sound_strip(scene, name: str = ""):
    """The sound strip to use: the named one, else the active strip when it is a sound
    strip (or a strip generated from one), else the only sound strip of the scene."""
    return _find_strip(scene, name, "sound_strip", compat.is_sound)


def find_movie_strip(scene, name: str = ""):
    """The movie strip that drives a job: the named one, else the active strip when it is a
    movie strip (or a strip generated from one), else the only movie strip of the scene."""
    return _find_strip(scene, name, "movie_strip", compat.is_movie)


def find_source(scene, name: str = ""):
    """The driving strip of the panel's choice (a sound strip, or a movie strip)."""
    settings = settings_of(scene)
    if settings is not None and settings.driver == "MOVIE":
        return find_movie_strip(scene, name)
    return find_sound_strip(scene, name)


def frozen_regions(scene, source) -> list[int]:
    """The regions frozen in the Regions list of the frames strip generated from ``source``."""
    sid = source.get(TAG_SOUND_ID) if source is not None else None
    if not sid:
        return []
    for g in compat.all_strips(scene.sequence_editor):
        if g.get(TAG_SOURCE) == sid and g.get("angie_role") == "frames":
            return [k for k, r in enumerate(g.angie.regions) if r.frozen]
    return []


def safe_name(name: str) -> str:
    """A strip name as a folder name: path separators and characters Windows refuses
    become '_' (non-ASCII letters stay)."""
    out = re.sub(r'[<>:"/\\|?*\x00-\x1f]', "_", name).strip().rstrip(".")
    return out or "strip"


# --------------------------------------------------------------------------- inputs
def resolve_audio(strip) -> tuple[str, str, str]:
    """(path, extension when the sound is packed into the .blend, error)."""
    sound = getattr(strip, "sound", None)
    if sound is None:
        return "", "", f"The sound strip '{strip.name}' has no sound; pick another strip"
    if sound.packed_file is not None:
        return "", os.path.splitext(sound.filepath)[1] or ".wav", ""
    path = compat.sound_filepath(strip)
    if not path:
        return "", "", f"The sound strip '{strip.name}' has no file; pick another strip"
    if not os.path.isfile(path):
        return path, "", (f"The sound file of '{strip.name}' is missing ({path}); relink it "
                            "(File > External Data > Find Missing Files)")
    return path, "", ""


def resolve_image(settings) -> tuple[str, str, str, str]:
    """(path, extension when the image is packed into the .blend, label, error)."""
    if settings.image_source == "IMAGE":
        img = settings.image
        if img is None:
            return "", "", "", "Choose a reference image (an image datablock or a file)"
        if img.packed_file is not None:
            return "", os.path.splitext(img.filepath)[1] or ".png", img.name, ""
        if img.source not in {"FILE", "SEQUENCE"} or not img.filepath:
            return "", "", img.name, (f"The image '{img.name}' has no file on disk; save it "
                                        "(Image > Save As) or pick a file")
        path = bpy.path.abspath(img.filepath, library=img.library)
    else:
        if not settings.image_path:
            return "", "", "", "Choose a reference image (a picture of the speaker)"
        path = bpy.path.abspath(settings.image_path)
    label = os.path.basename(path)
    if not path.startswith("//") and not os.path.isabs(path):
        path = os.path.abspath(path)
    if os.path.isdir(path):
        return path, "", label, f"The reference image '{path}' is a folder; choose a picture file"
    if not os.path.isfile(path):
        return path, "", label, f"The reference image '{path}' does not exist; choose another file"
    return path, "", label, ""


def resolve_model(settings) -> tuple[str, str]:
    given = settings.model_path
    path = bpy.path.abspath(given) if given else env.default_model_path()
    if not os.path.isabs(path):
        path = os.path.abspath(path)
    if not os.path.isfile(path):
        if not given:
            return path, (f"Model missing: the sample model is not in the add-on ({path}); "
                          "choose a .safetensors model file")
        return path, f"Model missing: '{path}' does not exist; choose a .safetensors model file"
    if path.lower().endswith((".pt", ".pth", ".ckpt", ".pkl", ".bin")):
        return path, (f"The model '{os.path.basename(path)}' is a pickle file, which can run "
                      "code and is never loaded; use a .safetensors model")
    return path, ""


def resolve_output(scene, settings, strip_name: str) -> tuple[str, str, str]:
    """(absolute job folder, folder as the strips store it, error)."""
    given = settings.output_dir.strip() or "//angie/"
    if given.startswith("//") and not bpy.data.filepath:
        return "", "", (f"The output folder '{given}' is relative to the .blend file, which is "
                        "not saved yet: save the file or choose an absolute output folder")
    sub = safe_name(strip_name) if settings.use_strip_subfolder else ""
    if given.startswith("//"):
        rel = given.rstrip("/\\")
        rel_given = (rel + "/" + sub) if sub else rel
        abs_dir = os.path.normpath(bpy.path.abspath(rel_given))
        shown = rel_given if rel_given != "/" else "//"
    else:
        abs_dir = os.path.normpath(os.path.join(os.path.abspath(os.path.expanduser(given)), sub))
        shown = abs_dir
    addon_dir = os.path.normpath(env.ADDON_DIR)
    if abs_dir == addon_dir or abs_dir.startswith(addon_dir + os.sep):
        return abs_dir, shown, ("The output folder is inside the add-on's own folder; choose "
                                "another output folder")
    if os.path.isfile(abs_dir):
        return abs_dir, shown, f"The output folder '{abs_dir}' is a file; choose a folder"
    return abs_dir, shown, ""


def resolve_movie(strip) -> tuple[str, str]:
    """(video path, error).  Whether it has a readable video stream the worker tells."""
    path = compat.movie_filepath(strip)
    if not path:
        return "", f"The movie strip '{strip.name}' has no file; pick another strip"
    if not os.path.isfile(path):
        return path, (f"The video file of '{strip.name}' is missing ({path}); relink it "
                      "(File > External Data > Find Missing Files)")
    return path, ""


# --------------------------------------------------------------------------- model header
def model_num_regions(path: str) -> int | None:
    """K from the model file's header (no tensor read); None when it is not a model."""
    try:
        return peek(path)[0].num_regions
    except AngieInputError:
        return None


def overlay_colors(settings, model_path: str) -> list[tuple] | None:
    """Colours for ``--overlay-colors`` (None: the worker's default palette)."""
    if settings.overlay_color_mode == "PALETTE" and settings.overlay_opacity >= 0.999:
        return None
    k = model_num_regions(model_path)
    if not k:
        return None
    if settings.overlay_color_mode == "SINGLE":
        r, g, b, a = settings.overlay_color
        return [(r, g, b, a * settings.overlay_opacity)] * k
    return palette(k, settings.overlay_opacity)


# --------------------------------------------------------------------------- gather
def freeze_text(settings, frozen=()) -> str:
    """--freeze: the panel's Frozen Regions and the regions frozen in the Regions list."""
    given = [v.strip() for v in settings.freeze.split(",") if v.strip()]
    ks = sorted({int(v) for v in given if v.isdigit()} | {int(k) for k in frozen})
    bad = [v for v in given if not v.isdigit()]
    return ",".join(bad + [str(k) for k in ks])      # a typo reaches the worker, which names it


def worker_options(settings, model_path: str, frozen=(), driving: bool = False) -> list[str]:
    """The worker's options from the panel; `driving`: a movie strip drives the motion,
    so the speech model's code choice is left out (the worker refuses it there)."""
    opts = ["--seed", str(int(settings.seed)),
            "--device", settings.device.lower(),
            "--precision", getattr(settings, "precision", "AUTO").lower()]
    if not driving:
        opts += ["--sampling", "top1" if settings.sampling == "TOP1" else "sample",
                 "--temperature", f"{settings.temperature:.6g}"]
        if settings.sampling == "SAMPLE" and settings.top_k > 0:
            opts += ["--top-k", str(int(settings.top_k))]
    if settings.overlay:
        opts += ["--overlay-width", f"{settings.overlay_width:.6g}"]
        if settings.overlay_labels:
            opts.append("--overlay-labels")
        cols = overlay_colors(settings, model_path)
        if cols:
            opts += ["--overlay-colors",
                     ";".join(",".join(f"{min(max(v, 0.0), 1.0):.4g}" for v in c) for c in cols)]
    else:
        opts.append("--no-overlay")
    if not settings.watermark:
        opts.append("--no-watermark")
    if abs(settings.energy - 1.0) > 1e-6:
        opts += ["--energy", f"{settings.energy:.4g}"]
    freeze = freeze_text(settings, frozen)
    if freeze:
        opts += ["--freeze", freeze]
    return opts


def gather(context=None, sound_strip: str = "", check_env: bool = False, scene=None,
           driver: str = "") -> tuple[Inputs | None, list[str]]:
    """Resolve a job's inputs; (Inputs, []) or (None, reasons).  ``driver`` 'SOUND' or
    'MOVIE' (default: the panel's choice); ``sound_strip`` names the driving strip."""
    from . import state
    scene = scene or compat.sequencer_scene(context)
    reasons: list[str] = []
    if scene is None:
        return None, ["No scene to work in"]
    settings = settings_of(scene)
    if settings is None:
        return None, ["The ANGIE add-on is not enabled"]
    if state.job.running:
        reasons.append("A generation is already running (Esc cancels it)")
    driver = driver or getattr(settings, "driver", "SOUND")
    audio = driving = ""
    packed_audio = ""
    if driver == "MOVIE":
        strip = find_movie_strip(scene, sound_strip)
        if strip is None:
            if sound_strip or settings.movie_strip:
                reasons.append(f"No movie strip named '{sound_strip or settings.movie_strip}' in the "
                               "sequencer; pick a movie strip")
            else:
                reasons.append("No movie strip selected: select a movie strip in the sequencer (or "
                               "choose one in the panel)")
        else:
            driving, why = resolve_movie(strip)
            if why:
                reasons.append(why)
    else:
        strip = find_sound_strip(scene, sound_strip)
        if strip is None:
            if sound_strip or settings.sound_strip:
                reasons.append(f"No sound strip named '{sound_strip or settings.sound_strip}' in the "
                               "sequencer; pick a sound strip")
            else:
                reasons.append("No sound strip selected: select a sound strip in the sequencer (or "
                               "choose one in the panel)")
        else:
            audio, packed_audio, why = resolve_audio(strip)
            if why:
                reasons.append(why)
            elif strip.frame_duration < 1:
                reasons.append(f"The sound strip '{strip.name}' is empty")
    image, packed_image, label, why = resolve_image(settings)
    if why:
        reasons.append(why)
    model, why = resolve_model(settings)
    if why:
        reasons.append(why)
    out_dir = out_given = ""
    if strip is not None:
        out_dir, out_given, why = resolve_output(scene, settings, strip.name)
        if why:
            reasons.append(why)
    python, why = env.worker_python()
    if why:
        reasons.append(why)
    elif python:
        st = env.env_status(python, wait=True) if check_env else env.peek_status(python)
        if st["state"] == "error":
            reasons.append(f"Dependencies: {st['message']}")
    if reasons:
        return None, reasons
    inputs = Inputs(
        scene_name=scene.name, strip_name=strip.name, audio=audio, image=image,
        image_label=label, model=model, out_dir=out_dir, out_dir_given=out_given,
        fmt="exr" if settings.output_format == "EXR" else "png", fps=compat.fps_text(scene),
        frames=int(strip.frame_duration), python=python,
        options=worker_options(settings, model, frozen_regions(scene, strip), driving=bool(driving)),
        packed_audio=packed_audio,
        packed_image=packed_image, driving=driving)
    return inputs, []


def blockers(context=None, scene=None) -> list[str]:
    """Why Generate cannot run now (empty: it can)."""
    _inputs, reasons = gather(context, scene=scene)
    return reasons
