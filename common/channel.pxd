# Compiled types of common/channel.py (Cython augmenting declarations, see common/robots.pxd).

cdef class DelayLine:
    cdef public object capacity
    cdef public object dropped
    cdef list _heap
    cdef object _counter

    cpdef bint push(self, release_ns, item) except -1
    cpdef list pop_due_entries(self, now_ns)

from common.frozen cimport Frozen

cdef class ChannelState(Frozen):
    cdef readonly object start_ns, ar1_last_s, ar1_last_ns, last_release_ns, drawn
    cdef readonly bint ge_bad

cdef class DrawResult(Frozen):
    cdef readonly ChannelState state
    cdef readonly tuple release_ns, delay_ns
    cdef readonly bint lost

cdef class NormalBlocks:
    cdef public object rng
    cdef list _block
    cdef Py_ssize_t _next

    cpdef double draw(self) except? -1.0

cpdef tuple _sample_delay_s(model, ChannelState state, t_in_ns, rng, NormalBlocks normals)
cpdef object _to_ns(double delay_s, double min_delay_s)
cpdef DrawResult draw_detailed(profile, ChannelState state, t_in_ns, rngs)
