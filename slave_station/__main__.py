"""``python -m slave_station``: the real-time process (see :mod:`slave_station.process`)."""

import sys

from slave_station.process import main

sys.exit(main())
