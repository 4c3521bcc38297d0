"""How the functional core declares its records, once, in Python.

Every per-period record of the core (observer and controller states, the station states,
the messages, device readings) is a class decorated ``@cython.dataclasses.dataclass`` whose
annotated class attributes are its fields, in ``__init__`` order::

    @cython.dataclasses.dataclass
    class DobState:
        tau_hat: Pair  # [N m]
        dq_prev: Pair  # [rad/s]

Without a C compiler (or with ``TELEOP_PURE_PYTHON=1``) this is a standard-library
dataclass (``==``, ``repr``, :func:`dataclasses.replace`; records are never mutated, by
convention). When ``setup.py`` compiles the hot-path modules, ``tools/pxdgen.py`` derives
their Cython declarations from the same annotations: the record becomes an extension type
with read-only C fields, several times cheaper to build and read than a Python object.
See ``docs/compiled.md`` for the conventions (``@cython.cclass``, ``@cython.ccall``).
"""

from __future__ import annotations

# A joint pair (two actuated joints), e.g. a position [rad] or a torque [N m].
Pair = tuple[float, float]
ZERO: Pair = (0.0, 0.0)

# Integer arguments of compiled step functions are annotated with this alias of int:
# Cython reads a bare ``int`` annotation as a C integer (other overflow semantics), and
# leaves an alias alone (a Python int, exactly as in the source).
Int = int
