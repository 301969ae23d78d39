"""What a run's files become: metrics, figures, summaries, the delivery audit, replay, and
the scheme comparison (``compare``, ``comparison``, ``energy``, ``stability``,
``tuning``). Reads tables; runs lockstep cells for the comparison; starts no real-time
process."""
