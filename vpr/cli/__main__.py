"""`python -m vpr.cli`: the `vpr` command."""

import sys

from . import main

sys.exit(main())
