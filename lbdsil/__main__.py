"""`python -m lbdsil`: the `lbdsil` console script."""

import sys

from lbdsil.cli import main

sys.exit(main())
