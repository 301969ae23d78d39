"""``python -m slave_station``: the real-time process (see :mod:`slave_station.process`)."""

from slave_station.process import main
from common.runner import exit_ignoring_late_signals

exit_ignoring_late_signals(main())
