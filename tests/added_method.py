"""A master-only method added as a module: a Controller subclass and one registry line.

PD on the delayed feedback with half the stiffness (the tests register it as
``pd-soft``); the slave runs its generic law on the command, so nothing else changes.
"""

from __future__ import annotations

from common.control.controllers import ControlInput, Controller, ControllerState, ControlOutput
from common.control.methods import Method
from common.messages import COMMAND_FLAG_SLAVE_DOB
from common.records import ZERO

#: The registry line of this method.
PD_SOFT = Method("pd-soft", "PD on the delayed feedback, half stiffness",
                 implementation="added_method:SoftPd")  # fmt: skip


class SoftPd(Controller):
    """``u = Kp/2 (q_m - p_d) + Kd (dq_m - w_d)``, the slave's DOB on."""

    def step(self, state: ControllerState, inp: ControlInput) -> tuple:
        kp, kd = self.gains
        u = tuple(
            0.5 * kp[i] * (inp.q_m[i] - inp.p_d[i]) + kd[i] * (inp.dq_m[i] - inp.w_d[i])
            for i in (0, 1)
        )
        out = ControlOutput(
            u, ZERO, ZERO, ZERO, ZERO, COMMAND_FLAG_SLAVE_DOB, ZERO, inp.p_d, inp.w_d
        )
        return state, out
