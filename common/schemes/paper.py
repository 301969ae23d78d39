"""``paper``: passive impedance-based second-order sliding mode control (the project's paper).

Its laws live with the stations: the master impedance controller, eq. (12)-(15), in
``master_station/controller.py`` and the slave's SOSM impedance controller, eq.
(16)-(25), in ``slave_station/controller.py``. It sends the messages (6)-(7) as they
are, with no payload. Its gains are the paper's Tables 1-2 (``[master]``, ``[slave]``);
the paper's own passivity conditions (34)-(37) are analysed by ``teleop passivity``
(:mod:`common.passivity`) and, as that module shows, are not met by the paper's own
gains at any frequency, so they are reported, not enforced.
"""

from __future__ import annotations

from collections.abc import Iterator

from common.config import ScenarioConfig
from common.schemes import Payload, Traits, Tuning

PAYLOAD = Payload(m2s=0, s2m=0)
TRAITS = Traits(station_laws=True, target_impedance=True, replayable=True)
# The slave impedance (16) stiffness: how hard the slave pulls to k_p x_m.
TUNING = Tuning(("slave.stiffness_n_per_m",))


def check(config: ScenarioConfig) -> Iterator[str]:
    """No condition is enforced for the paper's gains (module docstring)."""
    return iter(())
