"""``python -m bayesrisk`` runs the command line (see :mod:`bayesrisk.stereo.cli`)."""
import sys

from .stereo.cli import main

sys.exit(main())
