#!/usr/bin/env python3
"""A planar drifting craft (velocities x1, x2) with two propellers mounted 25 degrees off axis.

Each propeller's thrust is c_i*u_i*|u_i| (the sign of u_i is its direction of
rotation): x' = x + tau*(-0.5*x + R(25 deg) [1.3*u1*|u1|, 0.9*u2*|u2|]).
Standard library only; see protocol.py for the switches.

    python3 examples/simulators/thrusters2.py --port 9103
"""

import math

from protocol import serve

TAU, DRAG, ANGLE, C1, C2 = 0.05, 0.5, math.radians(25.0), 1.3, 0.9


def step(x, u):
    x1, x2 = x
    t1, t2 = C1 * u[0] * abs(u[0]), C2 * u[1] * abs(u[1])
    c, s = math.cos(ANGLE), math.sin(ANGLE)
    return [
        x1 + TAU * (-DRAG * x1 + c * t1 - s * t2),
        x2 + TAU * (-DRAG * x2 + s * t1 + c * t2),
    ]


if __name__ == "__main__":
    serve("the craft with two propellers", step, n=2, m=2)
