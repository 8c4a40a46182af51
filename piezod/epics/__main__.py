"""``python -m piezod.epics``: the same as ``piezod-ioc``."""

import sys

from piezod.epics.cli import main

sys.exit(main())
