"""Lightning callbacks: thin adapters over the metrics and the simulator code (rollouts, reasoning metrics,
prediction writing, the output lock, SIGTERM checkpoints). Part of :mod:`motvla.train`, under its rules."""
