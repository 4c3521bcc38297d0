# Compiled types of common/sim.py (Cython augmenting declarations, see common/robots.pxd):
# with these known as extension types, the loop calls their methods in C.
from common.channel cimport DelayLine
from common.core cimport PlayoutBuffer
from common.robots cimport Robot
