"""Lightning callbacks: thin adapters over the metrics and the simulator code."""
