"""``python -m master_station``: the real-time process (see :mod:`master_station.process`)."""

import sys

from master_station.process import main

sys.exit(main())
