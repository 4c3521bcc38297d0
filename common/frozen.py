"""Base of the station cores' state and output records (immutable by convention).

The cores pass small records every period. When compiled (setup.py), the ``.pxd`` beside
each module declares them as extension types with read-only C fields, which are several
times cheaper to build and read than NamedTuples; this base gives them what the
NamedTuples gave: ``_replace``, field-wise ``==`` and a readable ``repr``. Subclasses list
their fields in ``_fields`` in ``__init__`` order.

The step functions themselves are declared ``cpdef`` in those ``.pxd`` files, so that the
compiled modules call each other in C; they stay ordinary functions for Python callers.
"""

from __future__ import annotations

from typing import Any

# Integer arguments of the compiled step functions are annotated with this alias of int:
# Cython reads a bare ``int`` annotation as a type that their .pxd declarations cannot
# repeat, and leaves an alias alone (a Python object, exactly as in the source).
Int = int


class Frozen:
    """A record with named fields; a new record is made with :meth:`_replace`."""

    _fields: tuple[str, ...] = ()

    def _replace(self, **changes: Any) -> Any:
        """A copy with the given fields changed."""
        values = {f: changes.pop(f, getattr(self, f)) for f in self._fields}
        if changes:
            raise TypeError(f"{type(self).__name__} has no fields {sorted(changes)}")
        return type(self)(**values)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(getattr(self, f) == getattr(other, f) for f in self._fields)

    __hash__ = None  # type: ignore[assignment]  # records are compared by value, not hashed

    def __repr__(self) -> str:
        inner = ", ".join(f"{f}={getattr(self, f)!r}" for f in self._fields)
        return f"{type(self).__name__}({inner})"
