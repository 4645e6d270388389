"""`python -m core ...`: the command line of the ANGIE library."""
import os
import sys

from .cli import main

rc = main()
if sys.argv[1:2] == ["infer"]:
    # the interpreter's teardown with torch loaded takes most of a second; a job's files
    # are closed by now, so a finished or cancelled worker ends at once
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(rc)
sys.exit(rc)
