"""What a run's files are made into: metrics, figures, the delivery audit, replay, the
summary tables. Reads tables and writes files; runs no loop and starts no process."""
