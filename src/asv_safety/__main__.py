"""``python -m asv_safety``: the command line."""

import sys

from .cli import main

sys.exit(main())
