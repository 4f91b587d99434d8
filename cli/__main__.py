"""`python -m cookstate.cli ARGS` is `cookstate ARGS` (tests start the command this way from one interpreter)."""

import sys

from . import main

sys.exit(main())
