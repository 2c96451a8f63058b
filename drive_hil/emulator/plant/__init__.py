"""Pure plant dynamics: ``derivatives(x, u, params)`` with no I/O, clock or logging."""
