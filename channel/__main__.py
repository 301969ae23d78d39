"""``python -m channel``: the real-time relay (see :mod:`channel.relay`)."""

import sys

from channel.relay import main

sys.exit(main())
