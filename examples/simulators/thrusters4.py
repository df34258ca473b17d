#!/usr/bin/env python3
"""The same planar craft (velocities x1, x2) with four propellers at 0, 90, 45 and 135 degrees.

Propeller i pushes along (cos a_i, sin a_i) with thrust c_i*u_i*|u_i|; four
inputs for two states, so every next state is reached by a whole family of
inputs: x' = x + tau*(-0.5*x + sum_i c_i*u_i*|u_i|*(cos a_i, sin a_i)).
Standard library only; see protocol.py for the switches.

    python3 examples/simulators/thrusters4.py --port 9104
"""

import math

from protocol import serve

TAU, DRAG = 0.05, 0.5
ANGLES = [math.radians(a) for a in (0.0, 90.0, 45.0, 135.0)]
GAINS = [0.8, 0.8, 0.5, 0.5]


def step(x, u):
    x1, x2 = x
    fx = sum(c * v * abs(v) * math.cos(a) for c, v, a in zip(GAINS, u, ANGLES))
    fy = sum(c * v * abs(v) * math.sin(a) for c, v, a in zip(GAINS, u, ANGLES))
    return [x1 + TAU * (-DRAG * x1 + fx), x2 + TAU * (-DRAG * x2 + fy)]


if __name__ == "__main__":
    serve("the craft with four propellers", step, n=2, m=4)
