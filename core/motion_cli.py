"""`python -m core motion`: core/direct.py."""
from .direct import motion_main as main  # noqa: F401
