#!/usr/bin/env python3
"""The pendulum source (l = 1, m = 1) as a black-box simulator.

The system the source controller and barrier were made for, known here only
through its answers: x1' = x1 + tau*x2, x2' = x2 + g*tau/l*sin(x1 + u/(m*l^2)).
Standard library only; see protocol.py for the protocol and the switches.

    python3 examples/simulators/pendulum_source.py --port 9105
"""

import math

from protocol import serve

TAU, G, L, M = 0.01, 9.8, 1.0, 1.0


def step(x, u):
    x1, x2 = x
    (u1,) = u
    return [x1 + TAU * x2, x2 + G * TAU / L * math.sin(x1 + u1 / (M * L**2))]


if __name__ == "__main__":
    serve("simulating the pendulum source", step, n=2, m=1)
