"""Control, every tick: the Controller, its behaviour table, path following."""
