# Compiled types of common/core.py (Cython augmenting declarations, see common/robots.pxd).

cdef class PlayoutBuffer:
    cdef public object period_ns
    cdef public object jitter_buffer_ns
    cdef public object base_ns
    cdef public object late
    cdef public object reanchors
    cdef list _heap
