# Compiled types of common/robots.py (Cython "augmenting" declarations, see setup.py).
# The .py stays the source of truth and runs unchanged without them; every name declared
# here must match it. Doubles only: C double arithmetic is Python float arithmetic.

ctypedef (double, double, double, double) Four
ctypedef (double, double, double, double, double) Five
ctypedef (double, double, double, double, double, double) Six
ctypedef (double, double, double, double, double, double, double, double, double, double) Ten

cpdef (double, double) _implicit_coulomb(
    double vf1, double vf2, double w11, double w12, double w22, double f1, double f2
)

cdef class Robot:
    cdef public object params
    cdef public object model
    cdef public object data
    cdef public double _b1, _b2, _fc1, _fc2, _v_eps
    cdef public bint _has_coulomb

    cpdef Five _core(self, double q1, double q2, double dq1, double dq2, double fx, double fy)
    cpdef Four step_floats(
        self, double q1, double q2, double dq1, double dq2, double t1, double t2,
        double fx, double fy, double dt_s
    )
    cpdef Six handle_floats(self, double q1, double q2)

cdef class Scara(Robot):
    cdef public object tip_frame_id
    cdef public double _l1, _l2
    cdef public object _q, _v
    cdef double[::1] _q_view, _v_view

cdef class Pantograph(Robot):
    cdef public object tip_l_frame_id, tip_r_frame_id
    cdef public tuple _a
    cdef public object _q, _v, _acc, _home_q
    cdef double[::1] _q_view, _v_view, _acc_view
    cdef double _fk_t1, _fk_t5
    cdef Ten _fk_last

    cpdef Ten _fk(self, double t1, double t5)
    cpdef Six _rates(
        self, double c1, double s1, double c5, double s5, double e2x, double e2y,
        double e3x, double e3y
    )
