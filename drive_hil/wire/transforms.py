"""Moved to :mod:`drive_hil.models.transforms` (model math, not the wire's). This name stays
for ``../shared/tools/lean_rt.py`` and ``lean_loop.py``, which import it; drive-hil itself
does not (the import-linter contract ignores this one import)."""

from drive_hil.models.transforms import (  # noqa: F401
    INV_SQRT3,
    SQRT3,
    abc_to_dq,
    clarke,
    dq_to_abc,
    inverse_clarke,
    inverse_park,
    park,
)
