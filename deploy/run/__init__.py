"""Running processes: what a real-time process and the launcher share, beneath the roots.

Owns the process plumbing: arguments and start-up checks (``process``), the child
protocol and its one answer to a dead parent (``child``), the log writer child and the
Parquet logs in parts (``log_writer``, ``parts``, ``tables``), the run directory
(``rundir``), what a loop asks of the OS (``realtime_os``: SCHED_FIFO, affinity), the
overload notices (``overload``) and progress lines (``progress``). Imports ``common``,
the stations' nodes and ``deploy.live``; never a composition root.
"""
