"""Functional core of teleop: models, observers, controllers, channels, messages.

Implements Dikyar et al., "Delay Compensation for Nonlinear Teleoperators Using
Predictor Observers", IECON 2010. Nothing in this package reads a clock, opens a
socket or draws from a global random generator.
"""

from common import accel as _accel

_accel.install()
