"""Control-law stages: pure computation with ``reset()``, no bus, no clock."""
