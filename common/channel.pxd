# Compiled types of common/channel.py (Cython augmenting declarations, see common/robots.pxd).

cdef class DelayLine:
    cdef public object capacity
    cdef public object dropped
    cdef list _heap
    cdef object _counter
