# Compiled type of common/frozen.py (Cython augmenting declarations, see common/robots.pxd).

cdef class Frozen:
    pass
