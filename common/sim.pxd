# Compiled types of common/sim.py (Cython augmenting declarations, see common/robots.pxd):
# with these known as extension types, the loop reads their fields and calls the robots'
# step in C.
from common.channel cimport ChannelState, DelayLine, DrawResult, draw_detailed
from common.controllers cimport ControlOutput
from common.core cimport (
    AppliedCommand,
    MasterCoreState,
    MasterOutput,
    PlayoutBuffer,
    SlaveCoreState,
    SlaveOutput,
    check_feedback,
    master_receive,
    master_step,
    slave_apply,
    slave_receive,
    slave_step,
)
from common.robots cimport Robot

cimport cython
