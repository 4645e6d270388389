"""The sidebar panel of the sequencer, in its own tab "ANGIE"."""
from __future__ import annotations

import os

import bpy

from . import checks, compat, env, models, state
from .properties import generated_strips


def _settings(context):
    scene = compat.sequencer_scene(context)
    return scene, (getattr(scene, "angie", None) if scene else None)


def _progress_box(layout, job):
    """A box with the job's progress bar (a label where UILayout.progress is missing)."""
    box = layout.box()
    if hasattr(box, "progress"):
        box.progress(factor=job.fraction(), type="BAR", text=job.status_text())
    else:
        box.label(text=job.status_text(), icon="TIME")
    return box


class _Base:
    bl_space_type = "SEQUENCE_EDITOR"
    bl_region_type = "UI"
    bl_category = "ANGIE"

    @classmethod
    def poll(cls, context):
        scene, settings = _settings(context)
        return settings is not None


def _draw_driver(layout, scene, settings):
    """What drives the gestures: a sound strip (speech) or a movie strip (a video)."""
    ed = scene.sequence_editor
    col = layout.column(align=True)
    col.row().prop(settings, "driver", expand=True)
    movie = settings.driver == "MOVIE"
    name_prop = "movie_strip" if movie else "sound_strip"
    if ed is not None:
        col.prop_search(settings, name_prop, ed, compat.all_strips_prop_name(ed), text="",
                        icon="FILE_MOVIE" if movie else "SOUND")
    else:
        col.label(text="No strips in this scene yet", icon="INFO")
    strip = checks.find_source(scene)
    if strip is not None and not getattr(settings, name_prop):
        col.label(text=f"Using '{strip.name}'", icon="CHECKMARK")


def keyed_strip(context):
    """The generated frames strip the Regions and Motion panels work on (the active one,
    else the only one), or None."""
    from ..operators.motion import _target
    return _target(context)[1]


class SEQUENCER_PT_angie(_Base, bpy.types.Panel):
    bl_label = "ANGIE Gestures"
    bl_idname = "SEQUENCER_PT_angie"

    def draw(self, context):
        layout = self.layout
        scene, settings = _settings(context)

        _draw_driver(layout, scene, settings)

        col = layout.column(align=True)
        col.label(text="Reference Image")
        col.row().prop(settings, "image_source", expand=True)
        if settings.image_source == "FILE":
            col.prop(settings, "image_path", text="")
        else:
            col.template_ID(settings, "image", open="image.open")

        # the button, greyed out with the reasons when it cannot run
        layout.separator()
        if state.job.running and state.job.kind == "generate":
            box = _progress_box(layout, state.job)
            box.label(text="Esc cancels; the previous result stays", icon="INFO")
            return
        reasons = checks.blockers(context)
        row = layout.row()
        row.scale_y = 1.4
        row.enabled = not reasons
        row.operator("angie.generate", icon="PLAY")
        for why in reasons:
            layout.label(text=why, icon="ERROR")
        if state.job.last_message:
            layout.label(text=state.job.last_message, icon="INFO")
        if not settings.watermark:
            layout.label(text="Watermark off (Output): frames carry metadata only", icon="ERROR")
        row = layout.row(align=True)
        sub = row.row(align=True)
        sub.enabled = bool(generated_strips(scene))
        sub.operator("angie.remove_generated", icon="TRASH")
        row.operator("angie.open_output_folder", text="", icon="FILE_FOLDER")


class SEQUENCER_PT_angie_model(_Base, bpy.types.Panel):
    bl_label = "Model"
    bl_parent_id = "SEQUENCER_PT_angie"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        scene, s = _settings(context)
        layout.prop(s, "model_path")
        path = bpy.path.abspath(s.model_path) if s.model_path else env.default_model_path()
        m = models.info(path, sample=not s.model_path) if os.path.isfile(path) else None
        layout.menu("ANGIE_MT_models", text=m.label() if m else "Choose a Model", icon="DOWNARROW_HLT")
        layout.prop(s, "device")
        layout.prop(s, "precision")
        layout.prop(s, "seed")
        layout.prop(s, "sampling")
        if s.sampling == "SAMPLE":
            layout.prop(s, "temperature")
            layout.prop(s, "top_k")
        python, why = env.worker_python()
        if why:
            layout.label(text="Dependencies not installed", icon="ERROR")
        else:
            st = env.env_status(python)
            icon = {"ok": "CHECKMARK", "checking": "TIME"}.get(st["state"], "ERROR")
            layout.label(text=st["message"] or "Checking the environment ...", icon=icon)


class SEQUENCER_PT_angie_output(_Base, bpy.types.Panel):
    bl_label = "Output"
    bl_parent_id = "SEQUENCER_PT_angie"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        scene, s = _settings(context)
        layout.prop(s, "output_format")
        layout.prop(s, "output_dir")
        layout.prop(s, "use_strip_subfolder")
        layout.prop(s, "watermark")
        if not s.watermark:
            layout.label(text="Watermark off: frames not marked as generated (metadata only)",
                         icon="ERROR")
        strip = checks.find_source(scene)
        if strip is not None:
            abs_dir, shown, why = checks.resolve_output(scene, s, strip.name)
            layout.label(text=why or f"Writes {shown}", icon="ERROR" if why else "FILE_FOLDER")


class SEQUENCER_PT_angie_overlay(_Base, bpy.types.Panel):
    bl_label = "Overlay"
    bl_parent_id = "SEQUENCER_PT_angie"

    def draw(self, context):
        layout = self.layout
        scene, s = _settings(context)
        row = layout.row(align=True)
        row.prop(s, "overlay")
        row.operator("angie.toggle_overlay", text="Hide" if s.show_overlay else "Show",
                     icon="HIDE_OFF" if s.show_overlay else "HIDE_ON")
        layout.prop(s, "live_overlay")
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.prop(s, "overlay_width")
        col.prop(s, "overlay_labels")
        col.prop(s, "overlay_color_mode")
        if s.overlay_color_mode == "SINGLE":
            col.prop(s, "overlay_color")
        col.prop(s, "overlay_opacity")


class ANGIE_UL_regions(bpy.types.UIList):
    """The regions of a generated strip: select (highlighted in the live overlay), hide
    (left out of the overlay), freeze (kept at the reference pose)."""
    bl_idname = "ANGIE_UL_regions"

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index=0):
        row = layout.row(align=True)
        row.label(text=(item.name or f"Region {index}") + ("  (frozen)" if item.frozen else ""),
                  icon="FREEZE" if item.frozen else "DOT")
        row.prop(item, "hidden", text="", emboss=False, icon="HIDE_ON" if item.hidden else "HIDE_OFF")
        op = row.operator("angie.freeze_region", text="", icon="FREEZE", depress=item.frozen)
        op.index = index


class SEQUENCER_PT_angie_regions(_Base, bpy.types.Panel):
    bl_label = "Regions"
    bl_parent_id = "SEQUENCER_PT_angie"

    def draw(self, context):
        layout = self.layout
        strip = keyed_strip(context)
        if strip is None or not len(strip.angie.regions):
            layout.label(text="Select a generated strip (Generate first)", icon="INFO")
            return
        layout.label(text=f"'{strip.name}'", icon="SEQUENCE")
        layout.template_list("ANGIE_UL_regions", "", strip.angie, "regions", strip.angie, "active_index",
                             rows=5)
        k = strip.angie.active_index
        if 0 <= k < int(strip.get("angie_regions", 0)):
            # the selected region's keyed values at the current frame (its curves are the
            # Graph Editor's channels "ANGIE region k" under the strip)
            col = layout.column(align=True)
            col.use_property_split = True
            col.use_property_decorate = False
            for p in ("x", "y", "sx", "sy", "rot"):
                col.prop(strip, f'["angie_r{k}_{p}"]', text=p)


class SEQUENCER_PT_angie_motion(_Base, bpy.types.Panel):
    bl_label = "Motion"
    bl_parent_id = "SEQUENCER_PT_angie"

    def draw(self, context):
        layout = self.layout
        scene, s = _settings(context)
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.prop(s, "energy")
        col.prop(s, "freeze")
        strip = keyed_strip(context)
        # takes: alternative motions, previewed in the live overlay before one is rendered
        box = layout.box()
        row = box.row(align=True)
        row.prop(s, "takes")
        row.operator("angie.make_takes", icon="SHADERFX")
        n = int(strip.get("angie_takes", 0)) if strip is not None else 0
        if n:
            chosen = int(strip.get("angie_take", 0))
            grid = box.grid_flow(columns=min(n + 1, 5), align=True)
            for i in range(n + 1):
                op = grid.operator("angie.choose_take", text="Generated" if i == 0 else f"Take {i}",
                                   depress=(i == chosen))
                op.take = i
            if not s.live_overlay:
                box.prop(s, "live_overlay", text="Preview with the Live Overlay")
        layout.prop(s, "render_all")
        row = layout.row(align=True)
        row.operator("angie.render_motion", icon="RENDER_ANIMATION")
        row.operator("angie.reset_motion", icon="LOOP_BACK")


class SEQUENCER_PT_angie_train(_Base, bpy.types.Panel):
    bl_label = "Train Speaker Model"
    bl_parent_id = "SEQUENCER_PT_angie"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        scene, s = _settings(context)
        t = s.train
        st = state.train
        if st.running:
            box = _progress_box(layout, st)
            box.operator("angie.pause_training", icon="PAUSE")
            box.label(text="Pause (or Esc) checkpoints; Resume continues later", icon="INFO")
            return
        col = layout.column()
        col.use_property_split = True
        col.use_property_decorate = False
        col.prop(t, "source")
        if t.source == "FOLDER":
            col.prop(t, "folder")
        else:
            n = len(compat.selected_movie_strips(scene))
            col.label(text=f"{n} movie strip(s) selected" if n else "Select the speaker's movie strips",
                      icon="SEQUENCE" if n else "INFO")
        col.prop(t, "name")
        col.prop(t, "preset")
        col.prop(t, "start")
        if t.start == "FILE":
            col.prop(t, "init_model")
        col.prop(t, "steps")
        col.prop(t, "device")
        if t.start != "SCRATCH":
            col.prop(t, "body_parts")
        col.prop(t, "models_dir")
        row = layout.row()
        row.scale_y = 1.3
        row.operator("angie.train_speaker", icon="OUTLINER_OB_ARMATURE")
        for run_dir, job in models.unfinished_runs():
            box = layout.box()
            box.label(text=f"Paused: {job.get('name', os.path.basename(run_dir))} ({job.get('created', '')})",
                      icon="PAUSE")
            row = box.row(align=True)
            row.operator("angie.train_speaker", text="Resume", icon="PLAY").resume = run_dir
            row.operator("angie.discard_training", text="Discard", icon="TRASH").run_dir = run_dir
        if st.last_message:
            layout.label(text=st.last_message, icon="INFO")
        for f, why in st.skipped:
            layout.label(text=f"Left out {os.path.basename(f)}: {why}", icon="ERROR")


CLASSES = (SEQUENCER_PT_angie, SEQUENCER_PT_angie_model, SEQUENCER_PT_angie_output,
           SEQUENCER_PT_angie_overlay, SEQUENCER_PT_angie_regions, SEQUENCER_PT_angie_motion,
           SEQUENCER_PT_angie_train)
LISTS = (ANGIE_UL_regions,)

# registers in order, unregisters in reverse
register, unregister = bpy.utils.register_classes_factory(LISTS + CLASSES)
