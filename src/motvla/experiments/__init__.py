"""Experiments built from the commands: the paper's ablation grid in miniature (``motvla ablate``) and the
manipulation table (``motvla table``), with the step runner they share, which benchmarks may build on.

May import: core, model, data, sim, inference, train (each step runs a command in its own process). Must never
be imported by anything but the cli and benchmarks."""
