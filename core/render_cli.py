"""`python -m core render`: core/direct.py."""
from .direct import render_main as main  # noqa: F401
