"""`python -m core ...`: the command line of the ANGIE library."""
import sys

from .cli import main

sys.exit(main())
