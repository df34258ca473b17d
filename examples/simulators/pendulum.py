#!/usr/bin/env python3
"""The pendulum target (l = 1.5, m = 1.5) as a black-box simulator.

x1 is the angle, x2 the angular velocity, the input a torque:
x1' = x1 + tau*x2, x2' = x2 + g*tau/l*sin(x1 + u/(m*l^2)). Standard library
only; see protocol.py for the protocol and the switches.

    python3 examples/simulators/pendulum.py --port 9100
"""

import math

from protocol import serve

TAU, G, L, M = 0.01, 9.8, 1.5, 1.5


def step(x, u):
    x1, x2 = x
    (u1,) = u
    return [x1 + TAU * x2, x2 + G * TAU / L * math.sin(x1 + u1 / (M * L**2))]


if __name__ == "__main__":
    serve("simulating the pendulum target", step, n=2, m=1)
