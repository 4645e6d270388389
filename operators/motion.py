"""The motion as animation: each region's readable properties (core/motion_file.py PROPS)
are custom properties of the generated frames strip, keyed once per frame in the
scene's action (so the Graph Editor and Dope Sheet show them under the strip, Blender's
own strip move and duplicate carry them, and they are saved and undone with the file).
Render Edited Motion writes the curves as a motion file and re-renders through the
worker (`python -m core render --keep-from`); Reset Motion keys the generated values
again.  Frame i of the motion is keyed at scene frame ``frame_start + i``.
"""
from __future__ import annotations

import json
import os

import bpy

from ..addon import compat, state
from ..core.errors import AngieInputError
from ..core.motion_file import PROPS, frames_to_props, props_to_frame, same_frame
from ..core.regions_file import read_regions
from ..addon.properties import TAG_DIR, TAG_FORMAT, TAG_ROLE, generated_strips
from .generate import ANGIE_OT_generate, JobRun
from .worker import Worker, one_line

TAG_REGIONS = "angie_regions"       # K: regions keyed on the strip
TAG_GENERATED = "angie_generated"   # the generated values, N * K * 5 (Reset Motion)


def prop_name(k: int, p: str) -> str:
    return f"angie_r{k}_{p}"


def _path(strip, name: str) -> str:
    return strip.path_from_id(f'["{name}"]')


def strip_curves(scene, strip) -> dict:
    """{(k, prop): F-curve} of the strip's keyed motion."""
    fcs = compat.fcurves_of(scene)
    K = int(strip.get(TAG_REGIONS, 0))
    if fcs is None or not K:
        return {}
    out = {}
    for k in range(K):
        for p in PROPS:
            fc = fcs.find(_path(strip, prop_name(k, p)))
            if fc is not None:
                out[(k, p)] = fc
    return out


def remove_curves(scene, strip) -> None:
    fcs = compat.fcurves_of(scene)
    if fcs is not None:
        for fc in strip_curves(scene, strip).values():
            fcs.remove(fc)


def key_motion(scene, strip, props: list) -> None:
    """Key per frame and region (x, y, sx, sy, rot) on the strip, replacing its curves."""
    remove_curves(scene, strip)
    n, K = len(props), len(props[0])
    strip[TAG_REGIONS] = K
    start = int(round(strip.frame_start))
    frames = [float(start + i) for i in range(n)]
    for k in range(K):
        for j, p in enumerate(PROPS):
            name = prop_name(k, p)
            strip[name] = float(props[0][k][j])
            strip.keyframe_insert(f'["{name}"]', frame=start, group=f"ANGIE region {k}")
            fc = compat.fcurves_of(scene).find(_path(strip, name))
            pts = fc.keyframe_points
            if len(pts) < n:
                pts.add(n - len(pts))
            co = [0.0] * (2 * n)
            co[0::2] = frames
            co[1::2] = [float(props[i][k][j]) for i in range(n)]
            pts.foreach_set("co", co)
            for kp in pts:
                kp.interpolation = "LINEAR"
            fc.update()


def import_motion(scene, strip, regions_path: str) -> int:
    """After a job: key its regions.json on the frames strip and keep them for Reset."""
    data = read_regions(regions_path)
    props = frames_to_props(data["frames"])
    key_motion(scene, strip, props)
    strip["angie_size"] = [int(data["width"]), int(data["height"])]
    strip[TAG_GENERATED] = [v for row in props for reg in row for v in reg]
    return len(props)


def generated_props(strip) -> list:
    flat = list(strip.get(TAG_GENERATED, []))
    K = int(strip.get(TAG_REGIONS, 0))
    if not K or not flat:
        return []
    per = K * len(PROPS)
    return [[tuple(flat[i * per + k * 5: i * per + k * 5 + 5]) for k in range(K)]
            for i in range(len(flat) // per)]


def current_props(scene, strip) -> list:
    """The keyed motion at each of the strip's frames (generated where a curve is gone)."""
    gen = generated_props(strip)
    curves = strip_curves(scene, strip)
    start = int(round(strip.frame_start))
    out = []
    for i, row in enumerate(gen):
        out.append([tuple(curves[(k, p)].evaluate(start + i) if (k, p) in curves else row[k][j]
                          for j, p in enumerate(PROPS)) for k in range(len(row))])
    return out


def frame_props(scene, strip, idx: int):
    """One frame's (x, y, sx, sy, rot) per region, from the curves (the live overlay)."""
    gen = generated_props(strip)
    if not 0 <= idx < len(gen):
        return None
    curves = strip_curves(scene, strip)
    f = int(round(strip.frame_start)) + idx
    return [tuple(curves[(k, p)].evaluate(f) if (k, p) in curves else gen[idx][k][j]
                  for j, p in enumerate(PROPS)) for k in range(len(gen[idx]))]


def write_edited(scene, strip, job_dir: str, path: str) -> list[int]:
    """The curves as a motion file; frames that match the job's regions.json are written
    as the job wrote them (so the worker keeps their files).  -> changed frame numbers."""
    old = read_regions(os.path.join(job_dir, "regions.json"))
    cur = current_props(scene, strip)
    if len(cur) != len(old["frames"]):
        raise AngieInputError(f"the strip's motion has {len(cur)} frames but '{job_dir}' holds "
                              f"{len(old['frames'])}; generate again")
    frames, changed = [], []
    for i, (row, was) in enumerate(zip(cur, old["frames"])):
        fr = props_to_frame(row)
        if same_frame(fr, was):
            frames.append({"mu": was["mu"], "cov": was["cov"]})
        else:
            frames.append(fr)
            changed.append(i + 1)
    head = {k: old[k] for k in ("format", "version", "fps", "n_frames", "width", "height",
                                "num_regions", "coordinates") if k in old}
    with open(path, "w", encoding="utf-8") as f:
        json.dump({**head, "frames": frames}, f)
    return changed


# --------------------------------------------------------------------------- operators
def _target(context):
    """The generated frames strip to work on: the active one, else the only one."""
    scene = compat.sequencer_scene(context)
    if scene is None:
        return None, None
    act = compat.active_strip(context)
    if act is not None and act.get(TAG_ROLE) == "frames" and act.get(TAG_REGIONS):
        return scene, act
    keyed = [s for s in generated_strips(scene, role="frames") if s.get(TAG_REGIONS)]
    return scene, (keyed[0] if len(keyed) == 1 else None)


class RenderRun(JobRun):
    """A re-render of an edited motion: the frames strip's curves -> the worker's render."""

    def __init__(self, inputs, scene, strip, render_all: bool):
        self.inputs = inputs
        self.tmp = ""
        self.job_id = str(strip.get("angie_job", ""))
        self.strip_name = strip.name
        self.scene_name = scene.name
        job_dir = bpy.path.abspath(strip.get(TAG_DIR, ""))
        self.job_dir = os.path.abspath(job_dir)
        import tempfile
        self.tmp = tempfile.mkdtemp(prefix="angie-edit-")
        motion = os.path.join(self.tmp, "edited.json")
        try:
            self.changed = write_edited(scene, strip, self.job_dir, motion)
        except AngieInputError:
            self.cleanup()
            raise
        fmt = str(strip.get(TAG_FORMAT, "png"))
        keep = [] if render_all else ["--keep-from", self.job_dir]
        self.argv = [inputs.python, "-s", "-m", "core", "render", "--exit-with-parent", "--motion", motion,
                     "--image", inputs.image, "--model", inputs.model, "--out", self.job_dir,
                     "--format", fmt, *keep, *_render_options(inputs.options), "--progress", "json"]
        from ..addon import env
        self.worker = Worker(self.argv, cwd=env.ADDON_DIR, env=env.worker_environ(), name="ANGIE worker")

    def finish(self):
        scene = bpy.data.scenes.get(self.scene_name)
        if scene is None or scene.sequence_editor is None:
            return False, f"The scene '{self.scene_name}' is gone; the frames are in {self.job_dir}"
        for s in generated_strips(scene):
            if bpy.path.abspath(s.get(TAG_DIR, "")) and \
                    os.path.abspath(bpy.path.abspath(s.get(TAG_DIR, ""))) == self.job_dir:
                compat.invalidate_strip_cache(s)
        return True, f"Rendered the edited motion: {len(self.changed)} frames changed, in {self.job_dir}"


#: infer's worker options (addon/checks.worker_options) that take a value, and those of
#: them and of its flags that `render` takes too (the rest shaped the motion, not the frames)
_VALUED = {"--seed", "--sampling", "--temperature", "--top-k", "--device", "--overlay-width",
           "--overlay-colors", "--energy", "--freeze", "--precision"}
_FOR_RENDER = {"--device", "--precision", "--overlay-width", "--overlay-colors", "--overlay-labels", "--no-overlay",
               "--no-watermark"}


def _render_options(opts: list) -> list:
    out, i = [], 0
    while i < len(opts):
        n = 2 if opts[i] in _VALUED else 1
        if opts[i] in _FOR_RENDER:
            out += opts[i:i + n]
        i += n
    return out


class ANGIE_OT_render_motion(bpy.types.Operator):
    """Render the frames again from the edited region curves (only changed frames unless
    Render All Frames is on)"""
    bl_idname = "angie.render_motion"
    bl_label = "Render Edited Motion"
    bl_options = {"REGISTER", "UNDO"}
    _run = None
    _timer = None
    # Generate's worker handling (progress, Esc, the modal timer, synchronous in the
    # background); a registered operator class cannot be subclassed, so it is borrowed
    poll = ANGIE_OT_generate.__dict__["poll"]
    _end, execute, invoke, modal, cancel = (ANGIE_OT_generate.__dict__[n] for n in
                                            ("_end", "execute", "invoke", "modal", "cancel"))
    _status, _close_ui = ANGIE_OT_generate.__dict__["_status"], ANGIE_OT_generate.__dict__["_close_ui"]

    def _start(self, context) -> bool:
        from ..addon import checks
        scene, strip = _target(context)
        if strip is None:
            self.report({"ERROR"}, "Select the generated strip whose motion to render (it has region curves)")
            return False
        inputs, reasons = checks.gather(context, str(strip.get("angie_sound_name", "")), scene=scene)
        if reasons:
            self.report({"ERROR"}, reasons[0])
            return False
        try:
            self._run = RenderRun(inputs, scene, strip, scene.angie.render_all)
        except (AngieInputError, RuntimeError, OSError) as e:
            self.report({"ERROR"}, one_line(str(e)))
            return False
        state.job.start("render", scene.name, strip.name)
        return True


class ANGIE_OT_reset_motion(bpy.types.Operator):
    """Restore the generated region curves of the strip (the edits are discarded)"""
    bl_idname = "angie.reset_motion"
    bl_label = "Reset Motion"
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        scene, strip = _target(context)
        gen = generated_props(strip) if strip is not None else []
        if not gen:
            self.report({"ERROR"}, "Select a generated strip that has region curves")
            return {"CANCELLED"}
        key_motion(scene, strip, gen)
        self.report({"INFO"}, f"Motion of '{strip.name}' reset to the generated one")
        return {"FINISHED"}


CLASSES = (ANGIE_OT_render_motion, ANGIE_OT_reset_motion)
