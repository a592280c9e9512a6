"""Fuzzers for what a truck parses from outside: the link decoders (:mod:`.links`) and the bundle loader
(:mod:`.bundles`). Tooling for benchmarks and tests; none of it ships to a truck."""
