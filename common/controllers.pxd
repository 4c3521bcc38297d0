# Compiled types of common/controllers.py (Cython augmenting declarations, see
# common/robots.pxd).
from common.frozen cimport Frozen
from common.smo cimport SmoParams, SmoState, smo_step

cdef class ControlInput(Frozen):
    cdef readonly object k, fb_cmd_seq, fb_seq
    cdef readonly tuple q_m, dq_m, p_d, w_d

cdef class ControlOutput(Frozen):
    cdef readonly tuple tau, q_ref, dq_ref, kp, kd, tau_master, p_est, w_est
    cdef readonly object flags

cdef class ControllerState(Frozen):
    cdef readonly SmoState smo
    cdef readonly bint aligned
    cdef readonly list history
    cdef readonly tuple cdob

cdef class Controller:
    cdef readonly object method, gains, history_len
    cdef readonly tuple J_nom, b_nom, plike_k, plike_b, cdob_zoh
    cdef readonly double dt_s, cdob_cutoff_rad_s, cdob_pole
    cdef readonly SmoParams smo
    cdef readonly bint plike_use_dob

    cpdef tuple step(self, ControllerState state, ControlInput inp)
