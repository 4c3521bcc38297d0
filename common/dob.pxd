# Compiled types of common/dob.py (Cython augmenting declarations, see common/robots.pxd).
from common.frozen cimport Frozen

cdef class DobParams(Frozen):
    cdef readonly tuple J_nom, b_nom, alpha, inv_beta
    cdef readonly double cutoff_rad_s, dt_s, pole

cdef class DobState(Frozen):
    cdef readonly tuple tau_hat, dq_prev

cpdef tuple dob_step(DobParams params, DobState state, tau_applied_prev, dq)
