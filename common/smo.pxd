# Compiled types of common/smo.py (Cython augmenting declarations, see common/robots.pxd).
from common.frozen cimport Frozen

cdef class SmoParams(Frozen):
    cdef readonly tuple J, b, K, alpha, beta, gamma, delta
    cdef readonly double slope_c, boundary_layer, dt_s
    cdef readonly object switching_sign

cdef class SmoState(Frozen):
    cdef readonly tuple p_hat, eta, p_e, w_e

cpdef double _switch(double sigma, double phi) except? -2.0

cpdef (double, double, double, double) _joint_step(
    double C, double dt, double phi, double sgn, double gain, double J, double alpha,
    double beta, double gamma, double delta, double p_hat, double eta, double p_e,
    double w_e, double u, double p_d, double w_d
)

cpdef SmoState smo_step(SmoParams params, SmoState state, u, p_d, w_d)
