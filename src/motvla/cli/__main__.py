"""``python -m motvla.cli``: the ``motvla`` command (what the console script runs)."""

from motvla.cli import main

main()
