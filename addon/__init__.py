"""Blender glue without model math: preferences, scene options, the sidebar panel and
the live overlay.  Version differences live in ``compat``; torch is never imported."""
from __future__ import annotations

import bpy
from bpy.app.handlers import persistent

from . import env, overlay, panel, preferences, properties, state

_MODULES = (preferences, properties, panel, overlay)


@persistent
def _on_load_post(*_args):
    """A new file: forget cached regions; a job of the previous file is gone."""
    state.file_loaded()
    overlay.clear_cache()
    if not state.job.running:
        state.job.last_message = ""


def register():
    for m in _MODULES:
        m.register()
    if _on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(_on_load_post)


def unregister():
    while _on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(_on_load_post)
    env.stop_timers()
    for m in reversed(_MODULES):
        m.unregister()
