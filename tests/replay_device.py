"""A second implementation of the device seam (docs/devices.md), for tests/test_devices.py.

It replays the joint states a slave log recorded (``SlaveState``), one per ``read()``, and
keeps the torques it is given, instead of simulating a robot: the core runs unchanged behind
any object with ``read()`` and ``apply()``.
"""

from __future__ import annotations

import math

from common.messages import SlaveState, keys
from common.model.devices import DeviceReading
from plumbing.logread import decode_record, iter_records

NAN2 = (math.nan, math.nan)


class ReplayDevice:
    """Recorded joint states of one station, in order; holds the last one at the end.

    Args:
        config: The station's configuration (unused: the log says where the robot was).
        role: ``"slave"`` (the only role a slave log has states for).
        log: The slave MCAP log to replay.
        pair: Its station pair.
        torques: Where the applied torques go (a CSV path), or ``""`` for nowhere;
            ``close()`` writes them all and then a line ``closed``.
    """

    def __init__(self, config, role, log, pair="default", torques=""):
        if role != "slave":
            raise ValueError("ReplayDevice replays a slave log")
        topic = keys(pair).slave_state
        self.states = [
            decode_record(r.topic, r.data, r.schema_name) for r in iter_records(log, [topic])
        ]
        if not self.states or not isinstance(self.states[0], SlaveState):
            raise ValueError(f"no {topic} in {log}")
        self.k = 0
        self.applied: list[tuple[float, float]] = []
        self.torques = torques

    def read(self) -> DeviceReading:
        s = self.states[min(self.k, len(self.states) - 1)]
        return DeviceReading(s.q_rad, s.dq_rad_s, s.x_m, (0.0, 0.0), (0.0, 0.0), NAN2, NAN2)

    def apply(self, tau_nm) -> None:
        self.applied.append((float(tau_nm[0]), float(tau_nm[1])))
        self.k += 1
        if self.torques and self.k % 500 == 0:
            self.flush()

    def flush(self) -> None:
        with open(self.torques, "w") as f:
            f.writelines(f"{a!r},{b!r}\n" for a, b in self.applied)

    def close(self) -> None:
        self.flush()
        if self.torques:
            with open(self.torques, "a") as f:
                f.write("closed\n")
