#!/usr/bin/env python3
"""A hovering rotor's altitude (mass 1.2): thrust c*w^2 of the rotor speed w >= 0.

x1 is the altitude error (m), x2 the vertical velocity (m/s), the input the
rotor speed w in [0, 12] (in hundreds of rad/s); thrust 0.16*w^2 N against
gravity: x1' = x1 + tau*x2, x2' = x2 + tau*(0.16*w^2/1.2 - 9.81). Standard
library only; see protocol.py for the switches.

    python3 examples/simulators/hover.py --port 9102
"""

from protocol import serve

TAU, G, MASS, C = 0.02, 9.81, 1.2, 0.16


def step(x, u):
    x1, x2 = x
    (w,) = u
    return [x1 + TAU * x2, x2 + TAU * (C * w * w / MASS - G)]


if __name__ == "__main__":
    serve("the hovering rotor", step, n=2, m=1)
