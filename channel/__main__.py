"""``python -m channel``: the real-time relay (see :mod:`channel.relay`)."""

from channel.relay import main
from common.runner import exit_ignoring_late_signals

exit_ignoring_late_signals(main())
