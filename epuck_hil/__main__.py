"""Allow ``python -m epuck_hil``."""

import sys

from epuck_hil.cli import main

sys.exit(main())
