"""``blender -c angie ...``: the add-on's command line (background mode).

    blender -c angie generate --audio speech.wav --image speaker.png --out /tmp/job \\
        [--model M.safetensors] [--fps 25] [--format png|exr] [--save job.blend] \\
        [--render preview.mp4] [--no-watermark] [--worker-python /path/to/python]
    blender -c angie generate --blend edit.blend --strip "Dialogue" --save edit.blend
    blender -c angie train --videos a.mp4 b.mov --name anna [--preset tiny|small|paper] \\
        [--from sample|scratch|M.safetensors] [--steps N] [--models-dir D] [--resume]
    blender -c angie env [--worker-python PY]

``generate`` makes a new scene (or opens ``--blend``), adds the audio as a sound strip,
runs the Generate operator synchronously, and optionally saves the .blend (paths made
relative to it) and renders the sequencer to a movie (H.264 + AAC), to which the worker
Python then adds the job's provenance metadata (``python -m core stamp``: a remux).
``train`` puts the videos as selected movie strips in an empty scene and runs Train
Speaker Model (Ctrl-C pauses it; ``--resume`` continues).  Exit status 0 on success, 2
with one line on stderr for bad input, a failed or a paused job, 1 for an internal error.
"""
from __future__ import annotations

import argparse
import glob
import os
import sys

import bpy

from ..addon import checks, compat, env
from ..core.errors import AngieInputError, one_line
from ..core.framerate import parse_fps
from ..core.regions_file import read_header

COMMAND_ID = "angie"
_handle = None


class CliError(Exception):
    """One line for stderr; exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        raise CliError(f"{self.prog}: {message}")

    def exit(self, status=0, message=None):
        if message:
            print(message, file=sys.stderr if status else sys.stdout)
        raise _Exit(status)


class _Exit(Exception):
    def __init__(self, status):
        self.status = status


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="blender -c angie", description="ANGIE co-speech gestures, headless")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)
    g = sub.add_parser("generate", help="generate a gesture video into the sequencer")
    g.add_argument("--audio", help="speech file; added as a sound strip to a new scene "
                   "(or to --blend's scene)")
    g.add_argument("--image", required=True, help="reference picture of the speaker")
    g.add_argument("--out", help="output folder (frames/, overlay/, regions.json); default: "
                   "the scene's setting, //angie/<strip>/")
    g.add_argument("--model", help="model file (.safetensors); default: the sample model")
    g.add_argument("--fps", default=None, help="frame rate of a new scene, e.g. 25, 29.97, 30000/1001 (default 25)")
    g.add_argument("--format", choices=("png", "exr"), default="png")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--sampling", choices=("top1", "sample"), default="top1")
    g.add_argument("--temperature", type=float, default=1.0)
    g.add_argument("--top-k", type=int, default=0)
    g.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    g.add_argument("--precision", choices=("auto", "fp32", "bf16", "fp16"), default="auto")
    g.add_argument("--no-overlay", action="store_true")
    g.add_argument("--overlay-width", type=float, default=2.0)
    g.add_argument("--overlay-labels", action="store_true")
    g.add_argument("--no-watermark", action="store_true",
                   help="no invisible watermark in the frames (the provenance metadata stays)")
    g.add_argument("--worker-python", default=os.environ.get("ANGIE_WORKER_PYTHON") or None,
                   help="python of an environment with the dependencies "
                   "(default: $ANGIE_WORKER_PYTHON, else the add-on preferences)")
    g.add_argument("--blend", help="open this .blend instead of making a new scene")
    g.add_argument("--strip", default="", help="sound strip of --blend to use (default: the "
                   "active or only one)")
    g.add_argument("--frame-start", type=int, default=1)
    g.add_argument("--channel", type=int, default=1)
    g.add_argument("--save", help="save the .blend here afterwards")
    g.add_argument("--render", help="render the sequencer to this movie (.mp4, H.264 + AAC)")
    t = sub.add_parser("train", help="train a speaker's model from videos (the panel's Train Speaker Model)")
    src = t.add_mutually_exclusive_group()
    src.add_argument("--videos", nargs="+", help="videos of the speaker with sound (mp4, mov, mkv, ...)")
    src.add_argument("--folder", help="a folder of such videos")
    t.add_argument("--name", required=True, help="name of the model (its file name too)")
    t.add_argument("--preset", choices=("tiny", "small", "paper"), default=env.SAMPLE_PRESET,
                   help=f"network size (default {env.SAMPLE_PRESET}: the sample model's, as in the panel)")
    t.add_argument("--from", dest="start", default="sample",
                   help="sample (fine-tune the sample model, default; needs its preset), scratch, "
                        "or a model file of the preset")
    t.add_argument("--steps", type=int, default=0,
                   help="steps of each stage (default 0: the preset's schedule, as train-speaker's)")
    t.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    t.add_argument("--body-parts", action="store_true",
                   help="find the joints with MediaPipe (installed by the preference 'MediaPipe "
                        "Pose') so a fine-tune keeps the model's part prior (the panel's Body Parts)")
    t.add_argument("--models-dir", default="", help="where the model goes (default: the add-on's user folder)")
    t.add_argument("--resume", action="store_true", help="continue the paused training of this name")
    t.add_argument("--worker-python", default=os.environ.get("ANGIE_WORKER_PYTHON") or None)
    e = sub.add_parser("env", help="which torch, which device, where it lives")
    e.add_argument("--worker-python", default=os.environ.get("ANGIE_WORKER_PYTHON") or None)
    return p


def _abs(path: str | None) -> str | None:
    return os.path.abspath(os.path.expanduser(path)) if path else None


def _set_worker_python(python: str | None) -> None:
    if not python:
        return
    prefs = env.preferences()
    if prefs is None:
        raise CliError("the ANGIE add-on is not enabled")
    prefs.env_mode = "EXISTING"
    prefs.python_path = _abs(python)


def _call(op, what: str, **kw) -> None:
    """Run an operator; its error report becomes the command's one line."""
    try:
        result = op(**kw)
    except RuntimeError as e:
        lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
        msg = lines[0] if lines else f"{what} failed"
        for prefix in ("Error: ", "Warning: "):
            if msg.startswith(prefix):
                msg = msg[len(prefix):]
        raise CliError(msg) from None
    if "FINISHED" not in result:
        raise CliError(f"{what} was cancelled")


def _run_operator(sound_name: str) -> str:
    _call(bpy.ops.angie.generate, "generation", sound_strip=sound_name)
    return ""


def _regions_size(folder: str) -> tuple[int, int] | None:
    try:
        head = read_header(os.path.join(folder, "regions.json"))
    except AngieInputError:
        return None
    return head["width"], head["height"]


def save_blend(path: str) -> None:
    """Save, with every path relative to the .blend (the folder can move as a whole)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    backup = path + "1"
    had_backup = os.path.exists(backup)
    bpy.ops.wm.save_as_mainfile(filepath=path, check_existing=False)
    bpy.ops.file.make_paths_relative()
    bpy.ops.wm.save_mainfile(filepath=path, check_existing=False)
    if not had_backup and os.path.exists(backup):
        os.remove(backup)             # the backup of our own first save


def render_movie(scene, path: str) -> str:
    """Render the scene's sequencer (its frame range) to an H.264 + AAC movie."""
    r = scene.render
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    compat.set_movie_output(r.image_settings)
    r.ffmpeg.format = "MPEG4"
    r.ffmpeg.codec = "H264"
    r.ffmpeg.constant_rate_factor = "HIGH"
    r.ffmpeg.audio_codec = "AAC"
    r.ffmpeg.audio_channels = "STEREO"
    r.ffmpeg.audio_mixrate = 48000
    r.use_sequencer = True
    r.use_file_extension = False
    r.filepath = path
    before = set(glob.glob(os.path.join(os.path.dirname(path), "*")))
    bpy.ops.render.render(animation=True, scene=scene.name)
    if os.path.isfile(path) and os.path.getsize(path) > 0:
        return path
    new = [p for p in glob.glob(os.path.join(os.path.dirname(path), "*")) if p not in before]
    stem = os.path.splitext(os.path.basename(path))[0]
    cand = [p for p in new if os.path.basename(p).startswith(stem)]
    if cand:
        os.replace(cand[0], path)
        return path
    raise CliError(f"the render wrote no movie at '{path}'")


def stamp_movie(path: str, job_dir: str) -> None:
    """Add the job's provenance record to the rendered movie's container metadata; the
    worker Python does it (PyAV), as Blender's own Python has no av."""
    import subprocess
    python, why = env.worker_python()
    if why:
        raise CliError(why)
    proc = subprocess.run([python, "-s", "-m", "core", "stamp", path, "--job", job_dir],
                          cwd=env.ADDON_DIR, env=env.worker_environ(), capture_output=True, text=True)
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()] or ["stamp failed"]
        raise CliError(f"the preview was rendered but its provenance metadata was not added: "
                       f"{lines[-1].removeprefix('angie: error: ')}")


def cmd_generate(a) -> int:
    if not a.audio and not a.blend:
        raise CliError("generate: give --audio (a new scene) or --blend (an existing one)")
    try:
        fps = parse_fps(a.fps) if a.fps else None
    except AngieInputError as e:
        raise CliError(str(e)) from None
    # the panel's ranges (addon/properties.py): Blender would clamp a value outside them
    rna = bpy.context.scene.angie.bl_rna.properties
    t_lo, t_hi = rna["temperature"].hard_min, rna["temperature"].hard_max
    if not t_lo - 1e-7 <= a.temperature <= t_hi:        # the property's float32 bound
        raise CliError(f"--temperature {a.temperature} must be between {t_lo:.3g} and {t_hi:.3g}; "
                       "use --sampling top1 for the most probable codes")
    if not rna["top_k"].hard_min <= a.top_k <= rna["top_k"].hard_max:
        raise CliError(f"--top-k {a.top_k} must be between 1 and {rna['top_k'].hard_max}, "
                       "or 0 to sample among all codes")
    image = _abs(a.image)
    if a.blend:
        blend = _abs(a.blend)
        if not os.path.isfile(blend):
            raise CliError(f"the .blend '{blend}' does not exist")
        bpy.ops.wm.open_mainfile(filepath=blend)
        new_scene = False
    else:
        bpy.ops.wm.read_homefile(use_empty=True)
        new_scene = True
    scene = bpy.context.scene
    if new_scene or fps:
        compat.set_scene_fps(scene, fps or 25.0)
    ed = scene.sequence_editor_create()
    sound_name = a.strip
    if a.audio:
        audio = _abs(a.audio)
        if not os.path.isfile(audio):
            raise CliError(f"the audio file '{audio}' does not exist; check --audio")
        name = os.path.splitext(os.path.basename(audio))[0] or "speech"
        try:
            sound = compat.top_strips(ed).new_sound(name, audio, a.channel, a.frame_start)
        except RuntimeError as e:
            raise CliError(f"the audio file '{audio}' cannot be opened as sound ({one_line(e)}); "
                           "use a wav, flac, mp3 or ogg file") from None
        if sound.frame_duration < 1:
            raise CliError(f"the audio file '{audio}' holds no sound (zero length)")
        sound_name = sound.name
        if new_scene:
            scene.frame_start = int(sound.frame_final_start)
            scene.frame_end = int(sound.frame_final_end) - 1
    s = scene.angie
    s.sound_strip = ""
    s.image_source = "FILE"
    s.image_path = image
    if a.model:
        s.model_path = _abs(a.model)
    if a.out:
        s.output_dir = _abs(a.out)
        s.use_strip_subfolder = False
    s.output_format = a.format.upper()
    s.seed = a.seed
    s.sampling = "TOP1" if a.sampling == "top1" else "SAMPLE"
    s.temperature = a.temperature
    s.top_k = a.top_k
    s.device = a.device.upper()
    s.precision = a.precision.upper()
    s.overlay = not a.no_overlay
    s.overlay_width = a.overlay_width
    s.overlay_labels = a.overlay_labels
    s.watermark = not a.no_watermark
    _set_worker_python(a.worker_python)

    _run_operator(sound_name)

    gen = [g for g in compat.all_strips(scene.sequence_editor) if g.get("angie_role") == "frames"
           and g.get("angie_sound_name") == (sound_name or g.get("angie_sound_name"))]
    out_dir = bpy.path.abspath(gen[-1].get("angie_dir", "")) if gen else (a.out or "")
    if new_scene:
        size = _regions_size(out_dir) if out_dir else None
        if size:
            w, h = size
            scene.render.resolution_x = w + (w % 2)      # H.264 needs even sizes
            scene.render.resolution_y = h + (h % 2)
            scene.render.resolution_percentage = 100
            # the strips were fitted to the new scene's default size (1920 x 1080): refit
            # them to the frames' own size, or the preview shows a 17x close-up
            for s in compat.all_strips(scene.sequence_editor):
                if s.get("angie_role") in ("frames", "overlay") and s.get("angie_dir") == gen[-1].get("angie_dir"):
                    s.transform.scale_x = s.transform.scale_y = min(scene.render.resolution_x / w,
                                                                    scene.render.resolution_y / h)
        scene.view_settings.view_transform = "Standard"   # show the frames as they are
        if gen:
            scene.frame_start = int(gen[-1].frame_final_start)
            scene.frame_end = int(gen[-1].frame_final_end) - 1
    if a.save:
        save_blend(_abs(a.save))
    if a.render:
        render_movie(scene, _abs(a.render))
        stamp_movie(_abs(a.render), out_dir)
    n = len(gen[-1].elements) if gen else 0
    parts = [f"angie: {n} frames in {out_dir}"]
    if a.save:
        parts.append(f"scene {_abs(a.save)}")
    if a.render:
        parts.append(f"preview {_abs(a.render)}")
    print("; ".join(parts), flush=True)
    return 0


def cmd_train(a) -> int:
    """The panel's Train Speaker Model in a new empty scene: the videos become selected
    movie strips (or the folder is the footage), then the same operator runs."""
    from ..addon import models
    _set_worker_python(a.worker_python)
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    if a.resume:
        run = os.path.join(models.runs_dir(), checks.safe_name(a.name))
        if models.read_job(run) is None:
            raise CliError(f"no paused training named '{a.name}' in {models.runs_dir()}; train it "
                           "without --resume")
        _call(bpy.ops.angie.train_speaker, "training", resume=run)
        return 0
    t = scene.angie.train
    t.name, t.preset, t.steps, t.device = a.name, a.preset, a.steps, a.device.upper()
    t.body_parts = a.body_parts
    t.models_dir = _abs(a.models_dir) or ""
    if a.start in ("sample", "scratch"):
        t.start = a.start.upper()
    else:
        t.start, t.init_model = "FILE", _abs(a.start)
    if a.folder:
        t.source, t.folder = "FOLDER", _abs(a.folder)
    elif a.videos:
        t.source = "SELECTED"
        ed = scene.sequence_editor_create()
        for i, path in enumerate(_abs(v) for v in a.videos):
            if not os.path.isfile(path):
                raise CliError(f"the video '{path}' does not exist")
            try:
                compat.top_strips(ed).new_movie(os.path.basename(path), path, 1 + i % 32, 1).select = True
            except RuntimeError:
                print(f"angie: left out {path}: Blender cannot open it as a movie", file=sys.stderr,
                      flush=True)
        if not compat.selected_movie_strips(scene):
            raise CliError("none of the --videos can be opened as a movie; give videos with sound "
                           "(mp4, mov, mkv, ...)")
    else:
        raise CliError("train: give --videos or --folder")
    _call(bpy.ops.angie.train_speaker, "training")
    return 0


def cmd_env(a) -> int:
    _set_worker_python(a.worker_python)
    python, why = env.worker_python()
    if why:
        raise CliError(why)
    st = env.env_status(python, wait=True)
    if st["state"] != "ok":
        raise CliError(st["message"])
    print(st["message"])
    return 0


def cli_main(argv) -> int:
    """The registered command: ``execute(argv) -> int``."""
    try:
        a = build_parser().parse_args(list(argv))
        if a.command == "generate":
            return cmd_generate(a)
        if a.command == "train":
            return cmd_train(a)
        if a.command == "env":
            return cmd_env(a)
        build_parser().print_help()
        return 2
    except _Exit as e:
        return int(e.status or 0)
    except CliError as e:
        print(f"angie: error: {one_line(str(e))}", file=sys.stderr, flush=True)
        return 2
    except Exception as e:  # noqa: BLE001 - a command line answers with one line
        print(f"angie: internal error: {type(e).__name__}: {one_line(str(e))}", file=sys.stderr,
              flush=True)
        return 1


def register():
    global _handle
    if _handle is None and hasattr(bpy.utils, "register_cli_command"):
        _handle = bpy.utils.register_cli_command(COMMAND_ID, cli_main)


def unregister():
    global _handle
    if _handle is not None:
        try:
            bpy.utils.unregister_cli_command(_handle)
        except ValueError:
            pass
        _handle = None
