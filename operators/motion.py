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

from ..addon import checks, compat, state
from ..core.errors import AngieInputError
from ..core.motion_file import PROPS, frames_to_props, props_to_frame, same_frame
from ..core.regions_file import read_regions
from ..addon.properties import TAG_DIR, TAG_FORMAT, TAG_ROLE, generated_strips
from .generate import ANGIE_OT_generate, JobRun
from .worker import Worker, one_line

TAG_REGIONS = "angie_regions"       # K: regions keyed on the strip
TAG_GENERATED = "angie_generated"   # the generated values, N * K * 5 (Reset Motion)
TAG_REF = "angie_ref_"              # + k: region k's reference pose (x, y, sx, sy, rot), once known
TAG_TAKE = "angie_take_"            # + i: take i's values, N * K * 5 (Make Takes)
TAG_TAKES = "angie_takes"           # how many takes the strip holds
TAG_CHOSEN = "angie_take"           # the take keyed on the strip (0: the generated motion)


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


def _key_region(scene, strip, k: int, start: int, values: list) -> None:
    """Key region k's five properties at frames start, start + 1, ... (values: per frame
    (x, y, sx, sy, rot)), replacing its curves."""
    n = len(values)
    frames = [float(start + i) for i in range(n)]
    fcs = compat.fcurves_of(scene)
    for j, p in enumerate(PROPS):
        name = prop_name(k, p)
        strip[name] = float(values[0][j])       # (the path of a property exists once it does)
        if fcs is not None:
            old = fcs.find(_path(strip, name))
            if old is not None:
                fcs.remove(old)
        strip.keyframe_insert(f'["{name}"]', frame=start, group=f"ANGIE region {k}")
        fcs = compat.fcurves_of(scene)
        fc = fcs.find(_path(strip, name))
        pts = fc.keyframe_points
        if len(pts) < n:
            pts.add(n - len(pts))
        co = [0.0] * (2 * n)
        co[0::2] = frames
        co[1::2] = [float(values[i][j]) for i in range(n)]
        pts.foreach_set("co", co)
        for kp in pts:
            kp.interpolation = "LINEAR"
        fc.update()


def key_motion(scene, strip, props: list) -> None:
    """Key per frame and region (x, y, sx, sy, rot) on the strip, replacing its curves."""
    remove_curves(scene, strip)
    K = len(props[0])
    strip[TAG_REGIONS] = K
    start = int(round(strip.frame_start))
    for k in range(K):
        _key_region(scene, strip, k, start, [row[k] for row in props])


def import_motion(scene, strip, regions_path: str, hidden=(), frozen=()) -> int:
    """After a job: key its regions.json on the frames strip and keep them for Reset; the
    Regions list gets one entry per region (``hidden``, ``frozen``: their flags, carried
    over from the strip this one replaces; the job froze ``frozen`` at the reference
    pose, so that pose is known for them)."""
    data = read_regions(regions_path)
    props = frames_to_props(data["frames"])
    parts = data.get("region_parts")
    parts = parts if isinstance(parts, list) and len(parts) == len(props[0]) else None
    key_motion(scene, strip, props)
    strip["angie_size"] = [int(data["width"]), int(data["height"])]
    strip[TAG_GENERATED] = flat_props(props)
    regs = strip.angie.regions
    regs.clear()
    for k in range(len(props[0])):
        r = regs.add()
        # a model trained with the part prior says which body part each region is
        r.name = f"Region {k}" + (f" ({parts[k]})" if parts and parts[k] else "")
        r.hidden = k in set(hidden)
        r.frozen = k in set(frozen)
        if r.frozen:
            strip[f"{TAG_REF}{k}"] = [float(v) for v in props[0][k]]
    return len(props)


def flat_props(props: list) -> list:
    return [float(v) for row in props for reg in row for v in reg]


def unflat_props(flat, K: int) -> list:
    flat = list(flat)
    per = K * len(PROPS)
    return [[tuple(flat[i * per + k * 5: i * per + k * 5 + 5]) for k in range(K)]
            for i in range(len(flat) // per)]


def region_flags(scene, source) -> dict:
    """{"hidden": [k], "frozen": [k]} of the frames strip generated from ``source``."""
    from ..addon.properties import TAG_SOUND_ID, TAG_SOURCE
    sid = source.get(TAG_SOUND_ID) if source is not None else None
    for g in generated_strips(scene, role="frames"):
        if sid and g.get(TAG_SOURCE) == sid:
            regs = g.angie.regions
            return {"hidden": [k for k, r in enumerate(regs) if r.hidden],
                    "frozen": [k for k, r in enumerate(regs) if r.frozen]}
    return {}


def reference_pose(strip, k: int):
    """Region k's reference pose (x, y, sx, sy, rot) when known, else None."""
    v = strip.get(f"{TAG_REF}{k}")
    return tuple(float(x) for x in v) if v is not None and len(v) == len(PROPS) else None


def set_frozen(scene, strip, k: int, frozen: bool) -> None:
    """Freeze: key region k at its reference pose on every frame; thaw: key its generated
    values again (the edits of a frozen region are gone either way)."""
    gen = generated_props(strip)
    start = int(round(strip.frame_start))
    if frozen:
        _key_region(scene, strip, k, start, [reference_pose(strip, k)] * len(gen))
    else:
        _key_region(scene, strip, k, start, [row[k] for row in gen])
    strip.angie.regions[k].frozen = frozen


def generated_props(strip) -> list:
    K = int(strip.get(TAG_REGIONS, 0))
    return unflat_props(strip.get(TAG_GENERATED, []), K) if K else []


def take_props(strip, i: int) -> list:
    """Take i's motion (1..N), or the generated one for 0; [] when there is none."""
    if i == 0:
        return generated_props(strip)
    K = int(strip.get(TAG_REGIONS, 0))
    return unflat_props(strip.get(f"{TAG_TAKE}{i}", []), K) if K else []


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
        # a pasted copy shares its original's folder: its edit renders into a folder of its
        # own (the unchanged frames copied from the shared one), so the original keeps its frames
        self.out_dir = self.job_dir
        if _shares_folder(scene, strip, self.job_dir):
            self.out_dir = _unique_sibling(self.job_dir, checks.safe_name(strip.name))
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
                     "--image", inputs.image, "--model", inputs.model, "--out", self.out_dir,
                     "--format", fmt, *keep, *_render_options(inputs.options), "--progress", "json"]
        from ..addon import env
        self.worker = Worker(self.argv, cwd=env.ADDON_DIR, env=env.worker_environ(), name="ANGIE worker")

    def finish(self):
        scene = bpy.data.scenes.get(self.scene_name)
        if scene is None or scene.sequence_editor is None:
            return False, f"The scene '{self.scene_name}' is gone; the frames are in {self.job_dir}"
        if self.out_dir != self.job_dir:
            strip = compat.get_strip(scene.sequence_editor, self.strip_name)
            if strip is None:
                return False, f"The strip '{self.strip_name}' is gone; the frames are in {self.out_dir}"
            given = str(strip.get(TAG_DIR, ""))
            rel = given.startswith("//") and bpy.data.filepath
            strip[TAG_DIR] = bpy.path.relpath(self.out_dir) if rel else self.out_dir
            strip.directory = os.path.join(bpy.path.relpath(self.out_dir) if rel else self.out_dir, "frames") + os.sep
            compat.invalidate_strip_cache(strip)
            return True, (f"Rendered the edited motion of '{self.strip_name}' into a folder of its own "
                          f"(its original keeps the shared one): {self.out_dir}")
        for s in generated_strips(scene):
            if bpy.path.abspath(s.get(TAG_DIR, "")) and \
                    os.path.abspath(bpy.path.abspath(s.get(TAG_DIR, ""))) == self.job_dir:
                compat.invalidate_strip_cache(s)
        return True, f"Rendered the edited motion: {len(self.changed)} frames changed, in {self.job_dir}"


def _shares_folder(scene, strip, job_dir: str) -> bool:
    """Another frames strip (a pasted copy, or the original of one) shows this job folder."""
    for s in generated_strips(scene, role="frames"):
        if s.name != strip.name and s.get(TAG_DIR) and \
                os.path.abspath(bpy.path.abspath(s.get(TAG_DIR, ""))) == job_dir:
            return True
    return False


def _unique_sibling(job_dir: str, name: str) -> str:
    base = f"{job_dir.rstrip(os.sep)}-{name}"
    out, n = base, 2
    while os.path.exists(out):
        out, n = f"{base}-{n}", n + 1
    return out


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


class _WorkerOperator:
    """Generate's worker handling (progress, Esc, the modal timer, synchronous in the
    background), borrowed: a registered operator class cannot be subclassed.  The
    operator defines ``_start(context) -> bool`` that sets ``self._run``."""
    _run = None
    _timer = None
    poll = ANGIE_OT_generate.__dict__["poll"]
    _end, execute, invoke, modal, cancel, _status, _close_ui = (
        ANGIE_OT_generate.__dict__[n] for n in ("_end", "execute", "invoke", "modal", "cancel", "_status",
                                                "_close_ui"))


def _gather_for(context, scene, strip):
    """The job inputs of a generated strip: its own driver (sound or movie strip)."""
    from ..addon import checks
    return checks.gather(context, str(strip.get("angie_sound_name", "")), scene=scene,
                         driver=str(strip.get("angie_driver", "SOUND")))


class ANGIE_OT_render_motion(_WorkerOperator, bpy.types.Operator):
    """Render the frames again from the edited region curves (only changed frames unless
    Render All Frames is on)"""
    bl_idname = "angie.render_motion"
    bl_label = "Render Edited Motion"
    bl_options = {"REGISTER", "UNDO"}

    def _start(self, context) -> bool:
        scene, strip = _target(context)
        if strip is None:
            self.report({"ERROR"}, "Select the generated strip whose motion to render (it has region curves)")
            return False
        inputs, reasons = _gather_for(context, scene, strip)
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
        strip[TAG_CHOSEN] = 0
        refrozen = [k for k, r in enumerate(strip.angie.regions) if r.frozen and reference_pose(strip, k)]
        for k in refrozen:                  # frozen regions stay at the reference pose
            set_frozen(scene, strip, k, True)
        self.report({"INFO"}, f"Motion of '{strip.name}' reset to the generated one"
                    + (f" (regions {', '.join(map(str, refrozen))} stay frozen)" if refrozen else ""))
        return {"FINISHED"}


# --------------------------------------------------------------------------- motion jobs
#: infer's worker options that `motion` takes too (the rest shape the frames)
_FOR_MOTION = {"--seed", "--sampling", "--temperature", "--top-k", "--device", "--energy", "--freeze"}


def _motion_options(opts: list, drop=()) -> list:
    out, i = [], 0
    while i < len(opts):
        n = 2 if opts[i] in _VALUED else 1
        if opts[i] in _FOR_MOTION and opts[i] not in drop:
            out += opts[i:i + n]
        i += n
    return out


class MotionRun(JobRun):
    """A `python -m core motion` job for a generated strip (no frames): its reference pose
    (energy 0, one frame) or its takes; ``apply`` puts the result on the strip."""

    def __init__(self, inputs, scene, strip, extra: list, apply):
        import tempfile
        from .generate import write_packed
        self.inputs = inputs
        self.job_id = str(strip.get("angie_job", ""))
        self.strip_name, self.scene_name = strip.name, scene.name
        self.apply = apply
        self.tmp = tempfile.mkdtemp(prefix="angie-motion-")
        audio, image = write_packed(inputs, scene, self.tmp)
        driver = ["--driving", inputs.driving] if inputs.driving else ["--audio", audio]
        self.argv = [inputs.python, "-s", "-m", "core", "motion", "--exit-with-parent", *driver,
                     "--image", image, "--model", inputs.model,
                     "--out", os.path.join(self.tmp, "motion.json"), "--fps", inputs.fps, *extra,
                     "--progress", "json"]
        from ..addon import env
        try:
            self.worker = Worker(self.argv, cwd=env.ADDON_DIR, env=env.worker_environ(), name="ANGIE worker")
        except RuntimeError:
            self.cleanup()
            raise

    def finish(self):
        scene = bpy.data.scenes.get(self.scene_name)
        ed = scene.sequence_editor if scene is not None else None
        strip = compat.get_strip(ed, self.strip_name)
        if strip is None or not strip.get(TAG_REGIONS):
            return False, f"The strip '{self.strip_name}' is gone; nothing was changed"
        ev = self.worker.done_event or {}
        paths = ev.get("motions") or [ev.get("out", "")]
        K, n = int(strip.get(TAG_REGIONS)), len(generated_props(strip))
        motions = []
        try:
            for p in paths:
                data = read_regions(p)
                if int(data["num_regions"]) != K:
                    raise AngieInputError(f"'{p}' has {data['num_regions']} regions, the strip {K}")
                motions.append(frames_to_props(data["frames"]))
        except AngieInputError as e:
            return False, one_line(str(e))
        return True, self.apply(scene, strip, motions, n)


def _apply_reference(k: int):
    def apply(scene, strip, motions, n):
        ref = motions[0][0]
        for j, reg in enumerate(ref):
            strip[f"{TAG_REF}{j}"] = [float(v) for v in reg]
        set_frozen(scene, strip, k, True)
        return f"Region {k} of '{strip.name}' frozen at the reference pose"
    return apply


def _apply_takes(scene, strip, motions, n):
    for i, m in enumerate(motions, 1):
        if len(m) != n:
            return f"Take {i} has {len(m)} frames, the strip {n}; nothing kept"
    for i in range(1, int(strip.get(TAG_TAKES, 0)) + 1):
        strip.pop(f"{TAG_TAKE}{i}", None)
    for i, m in enumerate(motions, 1):
        strip[f"{TAG_TAKE}{i}"] = flat_props(m)
    strip[TAG_TAKES] = len(motions)
    return (f"{len(motions)} takes of '{strip.name}' ready: pick one (Motion > Takes) to preview it in "
            "the live overlay, then Render Edited Motion")


class ANGIE_OT_freeze_region(_WorkerOperator, bpy.types.Operator):
    """Freeze the region at the reference pose (every frame keyed there), or thaw it back to
    the generated motion; the first freeze of a strip asks the worker for the reference pose"""
    bl_idname = "angie.freeze_region"
    bl_label = "Freeze Region"
    bl_options = {"REGISTER", "UNDO"}

    index: bpy.props.IntProperty(name="Region", default=-1, min=-1, options={"SKIP_SAVE"},
                                 description="The region (-1: the one selected in the Regions list)")

    def _region(self, context):
        scene, strip = _target(context)
        if strip is None or not generated_props(strip):
            return scene, strip, None, "Select a generated strip that has region curves"
        k = self.index if self.index >= 0 else strip.angie.active_index
        if not 0 <= k < len(strip.angie.regions):
            return scene, strip, None, (f"Region {k} is not one of the {len(strip.angie.regions)} regions "
                                        f"of '{strip.name}'; pick one in the Regions list")
        return scene, strip, k, ""

    def _instant(self, context):
        """Thaw, or freeze with a known reference pose: no worker.  None: the worker is needed."""
        scene, strip, k, why = self._region(context)
        if why:
            self.report({"ERROR"}, why)
            return {"CANCELLED"}
        reg = strip.angie.regions[k]
        if reg.frozen:
            set_frozen(scene, strip, k, False)
            self.report({"INFO"}, f"Region {k} of '{strip.name}' follows the generated motion again")
            return {"FINISHED"}
        if reference_pose(strip, k) is not None:
            set_frozen(scene, strip, k, True)
            self.report({"INFO"}, f"Region {k} of '{strip.name}' frozen at the reference pose")
            return {"FINISHED"}
        return None

    def execute(self, context):
        done = self._instant(context)
        return done if done is not None else _WorkerOperator.execute(self, context)

    def invoke(self, context, event):
        done = self._instant(context)
        return done if done is not None else _WorkerOperator.invoke(self, context, event)

    def _start(self, context) -> bool:
        scene, strip, k, why = self._region(context)
        if why:
            self.report({"ERROR"}, why)
            return False
        inputs, reasons = _gather_for(context, scene, strip)
        if reasons:
            self.report({"ERROR"}, reasons[0])
            return False
        try:
            self._run = MotionRun(inputs, scene, strip, ["--frames", "1", "--energy", "0",
                                                         *_motion_options(inputs.options, {"--energy", "--freeze"})],
                                  _apply_reference(k))
        except (RuntimeError, OSError) as e:
            self.report({"ERROR"}, one_line(str(e)))
            return False
        state.job.start("motion", scene.name, strip.name)
        return True


class ANGIE_OT_make_takes(_WorkerOperator, bpy.types.Operator):
    """Sample alternative motions for the generated strip (no frames: seconds); pick one in
    Takes to preview it in the live overlay, then Render Edited Motion"""
    bl_idname = "angie.make_takes"
    bl_label = "Make Takes"
    bl_options = {"REGISTER", "UNDO"}

    def _start(self, context) -> bool:
        scene, strip = _target(context)
        if strip is None or not generated_props(strip):
            self.report({"ERROR"}, "Select the generated strip to make takes of (it has region curves)")
            return False
        if strip.get("angie_driver") == "MOVIE":
            self.report({"ERROR"}, f"'{strip.name}' is driven by a movie strip, which gives one motion; "
                                   "takes sample the speech model: generate from a sound strip")
            return False
        inputs, reasons = _gather_for(context, scene, strip)
        if reasons:
            self.report({"ERROR"}, reasons[0])
            return False
        n = len(generated_props(strip))
        frozen = [k for k, r in enumerate(strip.angie.regions) if r.frozen]
        from ..addon import checks
        opts = checks.worker_options(scene.angie, inputs.model, frozen)
        try:
            self._run = MotionRun(inputs, scene, strip, ["--frames", str(n), "--takes", str(scene.angie.takes),
                                                         *_motion_options(opts)], _apply_takes)
        except (RuntimeError, OSError) as e:
            self.report({"ERROR"}, one_line(str(e)))
            return False
        state.job.start("motion", scene.name, strip.name)
        return True


class ANGIE_OT_choose_take(bpy.types.Operator):
    """Key this take's motion on the strip (the live overlay previews it; Render Edited
    Motion renders it); 0 is the generated motion"""
    bl_idname = "angie.choose_take"
    bl_label = "Choose Take"
    bl_options = {"REGISTER", "UNDO"}

    take: bpy.props.IntProperty(name="Take", default=1, min=0, max=16, options={"SKIP_SAVE"})

    def execute(self, context):
        scene, strip = _target(context)
        props = take_props(strip, self.take) if strip is not None else []
        if not props:
            have = int(strip.get(TAG_TAKES, 0)) if strip is not None else 0
            self.report({"ERROR"}, f"No take {self.take} on the selected strip (it has {have}); "
                                   "use Make Takes first")
            return {"CANCELLED"}
        key_motion(scene, strip, props)
        strip[TAG_CHOSEN] = self.take
        for k, r in enumerate(strip.angie.regions):     # a frozen region stays frozen
            if r.frozen and reference_pose(strip, k) is not None:
                set_frozen(scene, strip, k, True)
        self.report({"INFO"}, f"Take {self.take} keyed on '{strip.name}'" if self.take else
                    f"The generated motion keyed on '{strip.name}'")
        return {"FINISHED"}


CLASSES = (ANGIE_OT_render_motion, ANGIE_OT_reset_motion, ANGIE_OT_freeze_region, ANGIE_OT_make_takes,
           ANGIE_OT_choose_take)
