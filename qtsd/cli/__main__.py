"""`python -m qtsd.cli` is the `qtsd` command (the tests start it so, from a checkout)."""

import sys

from qtsd.cli.main import main

sys.exit(main())
