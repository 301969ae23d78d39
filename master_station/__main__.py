"""``python -m master_station``: the real-time process (see :mod:`master_station.process`)."""

from master_station.process import main
from common.runner import exit_ignoring_late_signals

exit_ignoring_late_signals(main())
