"""ANGIE: audio-driven co-speech gesture video generation (Liu et al., NeurIPS 2022).

A library with no bpy import.  Importing the package is cheap and does not import
torch: the Blender side imports the torch-free parts (config, regions file reading)
and runs the model in a worker process (`python -m core ...`).
"""
__version__ = "0.1.0"
