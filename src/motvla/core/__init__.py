"""The floor everything stands on: motvla's error classes (:mod:`motvla.core.errors`), safe file writing
(:mod:`motvla.core.files`: atomic writes, one-writer output locks, stale temp files) and the names of the size
presets (:mod:`motvla.core.presets`).

May import: the standard library only. Every other motvla package may import it; it imports none of them."""
