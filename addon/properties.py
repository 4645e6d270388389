"""Options of the generation, stored on the scene (``scene.angie``)."""
from __future__ import annotations

import bpy
from bpy.props import (BoolProperty, CollectionProperty, EnumProperty, FloatProperty, FloatVectorProperty,
                       IntProperty, PointerProperty, StringProperty)

from . import compat, env

TAG_SOURCE = "angie_source"     # on generated strips: the id of their sound strip
TAG_ROLE = "angie_role"         # "frames" | "overlay"
TAG_JOB = "angie_job"           # id of the job that made them
TAG_DIR = "angie_dir"           # the job's output folder (as given, may be //relative)
TAG_FORMAT = "angie_format"     # "png" | "exr"
TAG_SOUND_ID = "angie_id"       # on a sound strip: its id


def generated_strips(scene, role: str | None = None, source: str | None = None):
    ed = scene.sequence_editor if scene else None
    if ed is None:
        return []
    out = []
    for s in compat.all_strips(ed):
        if s.get(TAG_JOB) is None:
            continue
        if role is not None and s.get(TAG_ROLE) != role:
            continue
        if source is not None and s.get(TAG_SOURCE) != source:
            continue
        out.append(s)
    return out


def _update_show_overlay(self, context):
    scene = self.id_data
    for s in generated_strips(scene, role="overlay"):
        s.mute = not self.show_overlay


def _redraw(self, context):
    wm = getattr(context, "window_manager", None)
    for win in (wm.windows if wm else []):
        for area in win.screen.areas:
            if area.type == "SEQUENCE_EDITOR":
                area.tag_redraw()


class ANGIE_PG_train(bpy.types.PropertyGroup):
    """Options of Train Speaker Model (operators/train.py)."""
    source: EnumProperty(
        name="Footage",
        items=[("SELECTED", "Selected Strips", "The selected movie strips (their files, with the sound in them)"),
               ("FOLDER", "Folder", "Every video in a folder (mp4, mov, mkv, ...)")],
        default="SELECTED")
    folder: StringProperty(name="Footage Folder", description="Folder of videos of the speaker",
                           subtype="DIR_PATH", default="", options=compat.PATH_OPTIONS)
    name: StringProperty(name="Name", description="Name of the new model (its file name too)",
                         default="speaker")
    preset: EnumProperty(
        name="Preset",
        items=[("tiny", "Tiny", "64 x 64 px, 10 regions: trains in minutes on a CPU"),
               ("small", "Small", "128 x 128 px, 10 regions: trains in hours on a CPU"),
               ("paper", "Paper", "256 x 256 px, the paper's sizes: wants a GPU")],
        default=env.SAMPLE_PRESET)
    start: EnumProperty(
        name="Start From",
        items=[("SAMPLE", "Sample Model",
                f"Fine-tune the add-on's sample model (needs the {env.SAMPLE_PRESET.capitalize()} preset)"),
               ("FILE", "Model File", "Fine-tune a model file of the same preset"),
               ("SCRATCH", "Scratch", "Train every network from random weights")],
        default="SAMPLE")
    init_model: StringProperty(name="Model File", description="Model to fine-tune (.safetensors)",
                               subtype="FILE_PATH", default="", options=compat.PATH_OPTIONS)
    device: EnumProperty(
        name="Device", items=[("AUTO", "Auto", "CUDA when available, else the CPU"),
                              ("CPU", "CPU", "Always the CPU"),
                              ("CUDA", "CUDA", "An NVIDIA GPU")],
        default="AUTO")
    steps: IntProperty(name="Steps per Stage",
                       description="Training steps of each stage; 0: the preset's schedule (Tiny: motion 1000, "
                                   "vq 3000, gpt 1500, about 40 min for 10 min of footage on a 2-core CPU; "
                                   "Small: the sample model's, motion 2500, vq 3000, gpt 1500; motion 1000 when a "
                                   "fine-tune keeps the part prior, with Body Parts)",
                       default=0, min=0, max=1000000)
    body_parts: BoolProperty(
        name="Body Parts (MediaPipe)",
        description="Find the speaker's joints in the footage with MediaPipe Pose (install it: "
                    "Preferences > Add-ons > ANGIE > MediaPipe Pose) so that a fine-tune keeps "
                    "the model's part prior and its other stage-1 terms: regions stay on head, arms "
                    "and hands and keep their names. Off: a fine-tune of such a model trains "
                    "unsupervised regions",
        default=False)
    models_dir: StringProperty(name="Models Folder",
                               description="Where the model goes (empty: the add-on's user folder)",
                               subtype="DIR_PATH", default="", options=compat.PATH_OPTIONS)


class ANGIE_PG_settings(bpy.types.PropertyGroup):
    driver: EnumProperty(
        name="Driver", description="What drives the gestures",
        items=[("SOUND", "Sound Strip", "Speech: the model makes gestures to a sound strip"),
               ("MOVIE", "Movie Strip", "A video of a person: its motion is carried onto the picture")],
        default="SOUND")
    movie_strip: StringProperty(
        name="Movie Strip",
        description="Movie strip whose motion drives the gestures (empty: the active movie strip)",
        default="")
    sound_strip: StringProperty(
        name="Sound Strip",
        description="Sound strip that drives the gestures (empty: the active sound strip)",
        default="")
    image_source: EnumProperty(
        name="Image", description="Where the reference picture comes from",
        items=[("FILE", "File", "A picture file on disk"),
               ("IMAGE", "Image", "An image datablock of this file")],
        default="FILE")
    image_path: StringProperty(
        name="Reference Image", description="Picture of the speaker (PNG, JPEG, EXR, TIFF)",
        subtype="FILE_PATH", default="", options=compat.PATH_OPTIONS)
    image: PointerProperty(name="Reference Image", type=bpy.types.Image,
                           description="Image datablock with the picture of the speaker")
    model_path: StringProperty(
        name="Model", description="Model file (.safetensors); empty: the shipped sample model",
        subtype="FILE_PATH", default="", options=compat.PATH_OPTIONS)
    device: EnumProperty(
        name="Device", items=[("AUTO", "Auto", "CUDA when available, else the CPU"),
                              ("CPU", "CPU", "Always the CPU"),
                              ("CUDA", "CUDA", "An NVIDIA GPU")],
        default="AUTO")
    precision: EnumProperty(
        name="Precision",
        items=[("AUTO", "Auto", "bf16 on a GPU and on a CPU with bf16 hardware (AMX-BF16, AVX512-BF16), "
                                "else fp32: chosen by the worker at run time"),
               ("FP32", "FP32", "Full precision everywhere (slower where bf16 hardware exists)"),
               ("BF16", "BF16", "bf16 convolutions, fp32 geometry (correct everywhere, slow without bf16 hardware)"),
               ("FP16", "FP16", "fp16 convolutions (GPUs)")],
        default="AUTO")
    seed: IntProperty(name="Seed", description="Seed of the sampling", default=0, min=0)
    sampling: EnumProperty(
        name="Sampling",
        items=[("TOP1", "Top-1", "The most probable motion code (as in the paper)"),
               ("SAMPLE", "Sample", "Sample codes with a temperature and top-k")],
        default="TOP1")
    temperature: FloatProperty(name="Temperature", default=1.0, min=0.01, max=10.0)
    top_k: IntProperty(name="Top-K", description="Sample among the K most probable codes (0: all)",
                       default=0, min=0, max=4096)
    output_format: EnumProperty(
        name="Format",
        items=[("PNG", "PNG", "8-bit sRGB PNG frames"),
               ("EXR", "OpenEXR", "Half-float scene-linear OpenEXR frames")],
        default="PNG")
    output_dir: StringProperty(
        name="Output Folder",
        description="Folder of the generated frames ('//' is the folder of the .blend)",
        subtype="DIR_PATH", default="//angie/", options=compat.PATH_OPTIONS)
    use_strip_subfolder: BoolProperty(
        name="Subfolder per Strip",
        description="Write each sound strip's result in a subfolder named after the strip",
        default=True)
    overlay: BoolProperty(name="Overlay Strip",
                          description="Generate an overlay strip with the region ellipses",
                          default=True)
    show_overlay: BoolProperty(name="Show Overlay", description="Show the overlay strips",
                               default=True, update=_update_show_overlay)
    live_overlay: BoolProperty(name="Live Overlay",
                               description="Draw the regions over the generated strip in the preview",
                               default=False, update=_redraw)
    overlay_width: FloatProperty(name="Line Width", default=2.0, min=0.5, max=20.0)
    overlay_labels: BoolProperty(name="Labels", description="Draw each region's number",
                                 default=False)
    overlay_color_mode: EnumProperty(
        name="Colours",
        items=[("PALETTE", "Palette", "One hue per region"),
               ("SINGLE", "Single", "The same colour for every region")],
        default="PALETTE")
    overlay_color: FloatVectorProperty(name="Colour", subtype="COLOR_GAMMA", size=4, min=0.0, max=1.0,
                                       default=(1.0, 0.8, 0.1, 1.0))
    overlay_opacity: FloatProperty(name="Opacity", default=1.0, min=0.0, max=1.0,
                                   subtype="FACTOR")
    watermark: BoolProperty(
        name="Watermark",
        description="Mark the generated frames as generated with an invisible watermark in their "
                    "pixels (the provenance metadata is written either way)",
        default=True)
    # directing the motion (operators/motion.py)
    energy: FloatProperty(name="Gesture Energy",
                          description="0 still, 1 as predicted, 2 twice the gestures (the change "
                                      "from the reference pose scaled)",
                          default=1.0, min=0.0, max=2.0, subtype="FACTOR")
    freeze: StringProperty(name="Frozen Regions",
                           description="Regions that keep the reference pose on Generate, e.g. 3,7 "
                                       "(besides those frozen in the Regions list)", default="")
    takes: IntProperty(name="Takes", description="How many alternative motions Make Takes samples "
                                                 "(seed, seed + 1, ...)",
                       default=4, min=2, max=16)
    render_all: BoolProperty(name="Render All Frames",
                             description="Render every frame again, not only those whose motion changed",
                             default=False)
    train: PointerProperty(type=ANGIE_PG_train)


class ANGIE_PG_region(bpy.types.PropertyGroup):
    """One region of a generated strip, as the Regions list shows it."""
    hidden: BoolProperty(name="Hidden", description="Leave this region out of the live overlay",
                         default=False, update=_redraw)
    frozen: BoolProperty(name="Frozen",
                         description="Keyed at the reference pose (Freeze Region); Generate and Make "
                                     "Takes keep it there too",
                         default=False)


class ANGIE_PG_strip(bpy.types.PropertyGroup):
    """Per generated strip (``strip.angie``): its regions' list state.  Stored on the strip,
    so it is saved with the .blend and copied with the strip."""
    regions: CollectionProperty(type=ANGIE_PG_region)
    active_index: IntProperty(name="Region", description="The region highlighted in the live overlay",
                              default=0, min=0, update=_redraw)


CLASSES = (ANGIE_PG_train, ANGIE_PG_settings, ANGIE_PG_region, ANGIE_PG_strip)


def register():
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.Scene.angie = PointerProperty(type=ANGIE_PG_settings)
    compat.STRIP_CLASS.angie = PointerProperty(type=ANGIE_PG_strip)


def unregister():
    if hasattr(compat.STRIP_CLASS, "angie"):
        del compat.STRIP_CLASS.angie
    if hasattr(bpy.types.Scene, "angie"):
        del bpy.types.Scene.angie
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
