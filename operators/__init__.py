"""Operators (generate, remove, overlay toggle, output folder, dependency install, motion,
training), the worker launcher and the ``blender -c angie`` command.  No model math here:
the model runs in a worker process."""
from __future__ import annotations

import bpy

from . import cli, generate, install, motion, train, worker

CLASSES = generate.CLASSES + install.CLASSES + motion.CLASSES + train.CLASSES


def register():
    for c in CLASSES:
        bpy.utils.register_class(c)
    cli.register()


def unregister():
    worker.stop_all()
    cli.unregister()
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
