# SPDX-License-Identifier: GPL-3.0-or-later
"""ANGIE co-speech gestures for Blender's Video Sequence Editor.

Only registration lives here: the add-on is in ``addon/`` (preferences, scene options,
panel, overlay) and ``operators/`` (generate, remove, overlay toggle, output folder,
dependency install, worker launcher, ``blender -c angie``).  ``core/`` is the torch
library that runs in a separate worker process, never inside Blender.
"""
from . import addon, operators


def register():
    addon.register()
    operators.register()


def unregister():
    operators.unregister()
    addon.unregister()
