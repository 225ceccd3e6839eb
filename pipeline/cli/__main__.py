"""`python -m pipeline.cli ...` runs `soft ...`."""

import sys

from pipeline.cli import main

sys.exit(main())
