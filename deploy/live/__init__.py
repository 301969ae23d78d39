"""Live monitoring and recordings in rerun: what a run looks like while it runs and after.

Owns the shared-memory blocks a loop logs into and the feeds that read them
(``stream``), the live sender child (``sender``), and what goes into rerun: entities,
series, the 3D scene, the blueprint and recording.rrd (``recording``). Imports
``common`` only; ``recording`` imports nothing of ``stream``.
"""
