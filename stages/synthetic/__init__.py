"""The synthetic world: procedural skies (:mod:`.sky`) and an exact-transport scene
(:mod:`.transport`), seeded and pure, for tests, demos and benchmarks (paper §6-§7)."""
