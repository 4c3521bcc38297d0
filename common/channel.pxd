# Compiled types of common/channel.py (Cython augmenting declarations, see common/robots.pxd).

cdef class DelayLine:
    cdef public object capacity
    cdef public object dropped
    cdef list _heap
    cdef object _counter

from common.frozen cimport Frozen

cdef class ChannelState(Frozen):
    cdef readonly object start_ns, ar1_last_s, ar1_last_ns, last_release_ns, drawn
    cdef readonly bint ge_bad

cdef class DrawResult(Frozen):
    cdef readonly ChannelState state
    cdef readonly tuple release_ns, delay_ns
    cdef readonly bint lost
