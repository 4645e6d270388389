"""Add-on preferences: which Python runs the worker, and the dependency install."""
from __future__ import annotations

import bpy
from bpy.props import BoolProperty, EnumProperty, StringProperty

from . import compat, env, state


class ANGIE_AP_preferences(bpy.types.AddonPreferences):
    bl_idname = env.ADDON_PACKAGE

    env_mode: EnumProperty(
        name="Worker Environment",
        description="The Python environment that runs the model (torch never runs inside Blender)",
        items=[("PRIVATE", "Private Environment",
                "An environment the add-on installs into its own user folder"),
               ("EXISTING", "Existing Environment",
                "A Python 3.11 environment that already has the dependencies")],
        default="PRIVATE")
    python_path: StringProperty(
        name="Python", subtype="FILE_PATH", default="", options=compat.PATH_OPTIONS,
        description="The python executable (or the environment folder) with torch and the "
                    "other dependencies")
    torch_variant: EnumProperty(
        name="Torch Build",
        description="Which build of torch the installer downloads",
        items=[("CPU", "CPU", "The CPU build (smallest download, runs everywhere)"),
               ("CU128", "CUDA 12.8", "NVIDIA GPUs, CUDA 12.8 build (a few GB)"),
               ("CU130", "CUDA 13.0", "NVIDIA GPUs, CUDA 13.0 build (a few GB)")],
        default="CPU")
    torch_index_url: StringProperty(
        name="Torch Index URL", default="",
        description="Advanced: a package index for torch (empty: the PyTorch index of the "
                    "build above)")
    install_pose: BoolProperty(
        name="MediaPipe Pose",
        description="Install MediaPipe too (about 100 MB more): Train Speaker Model's Body Parts "
                    "finds the speaker's joints with it, so a fine-tune keeps the regions on "
                    "head, arms and hands",
        default=False)

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(self, "env_mode")
        if self.env_mode == "EXISTING":
            layout.prop(self, "python_path")
        else:
            col = layout.column()
            col.prop(self, "torch_variant")
            col.prop(self, "torch_index_url")
            col.prop(self, "install_pose")
            row = col.row()
            row.label(text=f"Location: {env.private_env_dir()}")
        python, why = env.worker_python()
        box = layout.box()
        if why:
            box.label(text=why, icon="ERROR")
        else:
            st = env.env_status(python)
            if st["state"] == "ok":
                box.label(text=st["message"], icon="CHECKMARK")
            elif st["state"] == "checking":
                box.label(text=f"Checking {python} ...", icon="TIME")
            else:
                box.label(text=st["message"] or "Not checked", icon="ERROR")
        row = layout.row(align=True)
        if state.install.running:
            row.label(text=state.install.status_text(), icon="TIME")
            row.label(text="Esc cancels")
        else:
            if self.env_mode == "PRIVATE":
                sub = row.row(align=True)
                sub.enabled = bool(bpy.app.online_access)
                sub.operator("angie.install_dependencies", icon="IMPORT")
            row.operator("angie.check_dependencies", icon="FILE_REFRESH")
        if self.env_mode == "PRIVATE" and not bpy.app.online_access:
            layout.label(text="Online access is off: allow it in Preferences > System > Network "
                              "to install the dependencies", icon="INFO")
        if state.install.last_message:
            layout.label(text=state.install.last_message)


CLASSES = (ANGIE_AP_preferences,)

# registers in order, unregisters in reverse
register, unregister = bpy.utils.register_classes_factory(CLASSES)
