#!/usr/bin/env python3
"""A lighter, shorter pendulum (l = 0.8, m = 0.6) whose input enters as an angle.

x1' = x1 + tau*x2,  x2' = x2 + g*tau/l * sin(x1 + u/(m*l^2)): the input wraps
with period 2*pi*m*l^2 = 2.41, so over U = [-10, 10] some sixteen inputs reach
each next state. Standard library only; see protocol.py for the switches.

    python3 examples/simulators/pendulum_wrapped.py --port 9101
"""

import math

from protocol import serve

TAU, G, L, M = 0.01, 9.8, 0.8, 0.6


def step(x, u):
    x1, x2 = x
    return [x1 + TAU * x2, x2 + G * TAU / L * math.sin(x1 + u[0] / (M * L**2))]


if __name__ == "__main__":
    serve("the wrapped pendulum", step, n=2, m=1)
