"""The floor everything stands on: motvla's error classes (:mod:`motvla.core.errors`), safe file writing
(:mod:`motvla.core.files`: atomic writes, one-writer output locks, stale temp files), what the CPU computes
natively (:mod:`motvla.core.hardware`) and the names the typed surfaces share (presets, dtypes:
:mod:`motvla.core.names`).

May import: the standard library only. Every other motvla package may import it; it imports none of them."""
