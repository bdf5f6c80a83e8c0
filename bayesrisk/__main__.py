"""``python -m bayesrisk`` runs the command line (see :mod:`bayesrisk.cli`)."""
import sys

from .cli import main

sys.exit(main())
