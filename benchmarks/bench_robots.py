"""Micro-benchmark of common.robots: microseconds per call for both robots.

Run: ``python benchmarks/bench_robots.py [--number N]``.
"""

from __future__ import annotations

import argparse
import timeit
from collections.abc import Callable

import numpy as np

from common.model.robots import PantographParams, Robot, ScaraParams, make_robot

DT_S = 1e-3  # [s]


def _calls(robot: Robot) -> dict[str, Callable[[], object]]:
    q = robot.home_q + np.array([0.05, -0.03])  # [rad]
    dq = np.array([0.3, -0.2])  # [rad/s]
    tau = np.array([1e-3, -2e-3])  # [N m]
    f = np.array([0.5, -0.2])  # [N]
    x = robot.forward_kinematics(q)  # [m]
    return {
        "forward_dynamics": lambda: robot.forward_dynamics(q, dq, tau),
        "forward_dynamics(f_handle)": lambda: robot.forward_dynamics(q, dq, tau, f_handle=f),
        "step": lambda: robot.step(q, dq, tau, DT_S),
        "step(f_handle)": lambda: robot.step(q, dq, tau, DT_S, f_handle=f),
        "step_rk4": lambda: robot.step_rk4(q, dq, tau, DT_S),
        "mass_matrix": lambda: robot.mass_matrix(q),
        "forward_kinematics": lambda: robot.forward_kinematics(q),
        "inverse_kinematics": lambda: robot.inverse_kinematics(x),
        "jacobian": lambda: robot.jacobian(q),
    }


def bench(number: int) -> list[tuple[str, str, float]]:
    """Return (robot, call, best microseconds per call) rows."""
    cases = [
        ("pantograph", make_robot("pantograph"), None),
        (
            "pantograph+coulomb",
            make_robot("pantograph", PantographParams(coulomb_nm=(2e-3, 2e-3))),
            ("step",),
        ),
        ("scara", make_robot("scara"), None),
        ("scara+coulomb", make_robot("scara", ScaraParams(coulomb_nm=(0.5, 0.2))), ("step",)),
    ]
    rows = []
    for label, robot, only in cases:
        for name, fn in _calls(robot).items():
            if only is not None and name not in only:
                continue
            fn()
            best = min(timeit.repeat(fn, number=number, repeat=5)) / number
            rows.append((label, name, best * 1e6))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--number", type=int, default=20000, help="calls per timing repeat")
    args = parser.parse_args(argv)
    print(f"{'robot':<20} {'call':<28} {'us/call':>8}")
    for label, name, us in bench(args.number):
        print(f"{label:<20} {name:<28} {us:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
