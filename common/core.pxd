# Compiled types of common/core.py (Cython augmenting declarations, see common/robots.pxd).

cdef class PlayoutBuffer:
    cdef public object period_ns
    cdef public object jitter_buffer_ns
    cdef public object base_ns
    cdef public object late
    cdef public object reanchors
    cdef list _heap

    cpdef push(self, seq, item, t_arrival_ns)
    cpdef pop_due(self, t_ns)

from common.controllers cimport Controller, ControllerState, ControlOutput
from common.dob cimport DobParams, DobState, dob_step
from common.frozen cimport Frozen

cdef class MasterParams(Frozen):
    cdef readonly Controller controller
    cdef readonly DobParams dob
    cdef readonly double torque_limit_nm

cdef class MasterCoreState(Frozen):
    cdef readonly object k, fb_seq, fb_epoch, fb_cmd_seq, rejected, fb_time_ns
    cdef readonly ControllerState ctrl
    cdef readonly DobState dob
    cdef readonly tuple tau_total_prev, p_d, w_d

cdef class MasterOutput(Frozen):
    cdef readonly ControlOutput control
    cdef readonly tuple tau_motor, tau_dis_hat

cdef class SlaveParams(Frozen):
    cdef readonly DobParams dob
    cdef readonly object hold_gains, watchdog_ns, max_command_age_ns
    cdef readonly double torque_limit_nm, max_command_torque_nm, max_command_angle_rad

cdef class AppliedCommand(Frozen):
    cdef readonly object epoch, seq, stamp_ns, flags
    cdef readonly tuple tau, q_ref, dq_ref, kp, kd

cdef class SlaveCoreState(Frozen):
    cdef readonly object k, cmd_received_ns, rejected, transit_min_ns
    cdef readonly DobState dob
    cdef readonly tuple tau_prev, q_hold, reject_reasons
    cdef readonly AppliedCommand cmd
    cdef readonly bint holding

cdef class SlaveOutput(Frozen):
    cdef readonly tuple tau, tau_dis_hat
    cdef readonly object cmd_seq, cmd_stamp_ns, cmd_epoch, flags

cpdef double _clip(double v, double limit)

cpdef str check_feedback(MasterCoreState state, epoch, seq, q, dq, t_ns)
cpdef tuple master_receive(MasterCoreState state, epoch, seq, cmd_seq, q, dq, t_ns=*)
cpdef tuple master_step(MasterParams params, MasterCoreState state, q_m, dq_m, tau_hand)
cpdef str check_command(SlaveParams params, SlaveCoreState state, AppliedCommand cmd, t_ns)
cpdef tuple slave_receive(SlaveParams params, SlaveCoreState state, AppliedCommand cmd, t_ns)
cpdef SlaveCoreState slave_apply(SlaveCoreState state, AppliedCommand cmd, t_ns)
cpdef tuple slave_step(SlaveParams params, SlaveCoreState state, t_ns, q, dq)
