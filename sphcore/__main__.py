"""``python -m sphcore ...``: the same as the ``sphcore`` command."""
import sys

from .cli import main

sys.exit(main())
