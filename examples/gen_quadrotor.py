#!/usr/bin/env python3
"""Writes examples/quadrotor.json and examples/quadrotor-tilted.json, and
checks them by a prototype apart from the engine (plain Python, no packages).

A planar quadrotor near hover, state (px, pz, θ, vx, vz, ω) as deviations
from hover, explicit Euler with step TAU. The source is commanded by thrust
and torque deviations (u1, u2): with T = m·g + u1,

    vx⁺ = vx − τ·(T/m)·sin θ,   vz⁺ = vz + τ·((T/m)·cos θ − g),   ω⁺ = ω + τ·u2/J,

an LQR gain of the linearisation (clamped to U) and the Riccati matrix as
the barrier. The target's two rotors are commanded by speed (v1, v2): each
gives thrust c·v², at arm ℓ, on a body 20 % heavier with 30 % more inertia.
Its exact inverse is a square root,

    v1,2 = sqrt((m̂·T/m ± Ĵ·u2/(J·ℓ)) / (2c)),

which reproduces the source's next state exactly wherever it lies in Û; the
prototype checks that on samples of S (largest mismatch, rounding level),
and how far the best affine controller (least squares on the same samples)
rises: a case the affine warm start cannot settle.

The tilted variant mounts both rotors ALPHA off the body axis: thrust then
acts along θ + α, so no input reproduces the source at hover (vx and vz
cannot both be matched), and the prototype finds, by a grid over Û at the
hover state, the least rise any controller can have there: above η, so the
variant must end `not_certified` whatever the network.

    python3 examples/gen_quadrotor.py            # rewrites both examples
    python3 examples/gen_quadrotor.py --check    # prototype figures only
    python3 examples/gen_quadrotor.py --out DIR --mass 1.1 --inertia 1.5 ...
                                                 # another job of the kind

Nothing here is trusted: `cbc-transfer check` verifies the source certificate.
"""

import argparse
import json
import math
import os
import random

G = 9.81


def matmul(a, b):
    return [[sum(a[i][k] * b[k][j] for k in range(len(b))) for j in range(len(b[0]))]
            for i in range(len(a))]


def transpose(a):
    return [list(r) for r in zip(*a)]


def add(a, b, s=1.0):
    return [[x + s * y for x, y in zip(ra, rb)] for ra, rb in zip(a, b)]


def eye(n):
    return [[float(i == j) for j in range(n)] for i in range(n)]


def inverse(a):
    n = len(a)
    m = [row[:] + e for row, e in zip(a, eye(n))]
    for c in range(n):
        p = max(range(c, n), key=lambda r: abs(m[r][c]))
        m[c], m[p] = m[p], m[c]
        pivot = m[c][c]
        m[c] = [v / pivot for v in m[c]]
        for r in range(n):
            if r != c:
                f = m[r][c]
                m[r] = [v - f * w for v, w in zip(m[r], m[c])]
    return [row[n:] for row in m]


def cholesky(a):
    n = len(a)
    low = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            s = a[i][j] - sum(low[i][k] * low[j][k] for k in range(j))
            low[i][j] = math.sqrt(s) if i == j else s / low[j][j]
    return low


def min_eigenvalue(a):
    """Smallest eigenvalue of a symmetric matrix (cyclic Jacobi)."""
    n = len(a)
    m = [row[:] for row in a]
    for _ in range(100):
        off = sum(m[i][j] ** 2 for i in range(n) for j in range(n) if i != j)
        if off < 1e-30:
            break
        for p in range(n):
            for q in range(p + 1, n):
                if abs(m[p][q]) < 1e-300:
                    continue
                theta = (m[q][q] - m[p][p]) / (2 * m[p][q])
                t = math.copysign(1.0, theta) / (abs(theta) + math.sqrt(theta * theta + 1))
                c = 1 / math.sqrt(t * t + 1)
                s = t * c
                for k in range(n):
                    mkp, mkq = m[k][p], m[k][q]
                    m[k][p], m[k][q] = c * mkp - s * mkq, s * mkp + c * mkq
                for k in range(n):
                    mpk, mqk = m[p][k], m[q][k]
                    m[p][k], m[q][k] = c * mpk - s * mqk, s * mpk + c * mqk
    return min(m[i][i] for i in range(n))


def dare(a, b, q, r):
    """The discrete Riccati equation by fixed-point iteration: (P, K), u = −K·x."""
    p = [row[:] for row in q]
    bt, at = transpose(b), transpose(a)
    for _ in range(200000):
        gain = matmul(inverse(add(r, matmul(matmul(bt, p), b))), matmul(matmul(bt, p), a))
        nxt = add(add(q, matmul(matmul(at, p), a)), matmul(matmul(matmul(at, p), b), gain), -1.0)
        nxt = [[0.5 * (nxt[i][j] + nxt[j][i]) for j in range(len(p))] for i in range(len(p))]
        change = max(abs(x - y) for rx, ry in zip(nxt, p) for x, y in zip(rx, ry))
        p = nxt
        if change < 1e-14 * max(abs(x) for row in p for x in row):
            break
    gain = matmul(inverse(add(r, matmul(matmul(bt, p), b))), matmul(matmul(bt, p), a))
    return p, gain


def round2(x, up):
    """x > 0 to two significant digits, up or down."""
    e = math.floor(math.log10(x)) - 1
    m = x / 10 ** e
    m = math.ceil(m) if up else math.floor(m)
    return float(f"{m}e{e}")


class Quadrotor:
    def __init__(self, a):
        self.a = a
        self.m, self.j = a.m, a.inertia_source
        self.mh, self.jh = a.m * a.mass, a.inertia_source * a.inertia
        self.c, self.arm, self.alpha = a.c, a.arm, math.radians(a.tilt)
        self.tau = a.tau

    # --- the linearisation at hover and the source's LQR design -----------
    def linearised(self):
        t = self.tau
        a = eye(6)
        for i in range(3):
            a[i][i + 3] = t
        a[3][2] = -t * G
        b = [[0.0, 0.0] for _ in range(6)]
        b[4][0] = t / self.m
        b[5][1] = t / self.j
        return a, b

    def design(self):
        a, b = self.linearised()
        q = [[0.0] * 6 for _ in range(6)]
        for i, w in enumerate(self.a.q):
            q[i][i] = w
        p, k = dare(a, b, q, [[self.a.r_thrust, 0.0], [0.0, self.a.r_torque]])
        a_cl = add(a, matmul(b, k), -1.0)
        low = cholesky(p)
        li = inverse(low)
        drop = add(p, matmul(matmul(transpose(a_cl), p), a_cl), -1.0)
        lam = min_eigenvalue(matmul(matmul(li, drop), transpose(li)))
        # B = xᵀ(P/s)x − 1 with the ellipsoid's tilt extent ANGLE.
        p_inv = inverse(p)
        s = self.a.angle ** 2 / p_inv[2][2]
        self.ps = [[v / s for v in row] for row in p]
        self.ps_inv = inverse(self.ps)
        self.k = [[-v for v in row] for row in k]  # u = k·x
        self.lam = lam
        self.extent = [math.sqrt(self.ps_inv[i][i]) for i in range(6)]
        # U: a quarter above each input's range on the ellipsoid.
        self.u_max = [round2(1.25 * math.sqrt(sum(self.k[i][a] * self.ps_inv[a][b2] * self.k[i][b2]
                                                  for a in range(6) for b2 in range(6))), True)
                      for i in range(2)]
        self.eta = round2(0.5 * lam, False)

    # --- dynamics --------------------------------------------------------
    def source(self, x, u):
        t, th = self.tau, x[2]
        acc = G + u[0] / self.m
        return [x[0] + t * x[3], x[1] + t * x[4], x[2] + t * x[5],
                x[3] - t * acc * math.sin(th), x[4] + t * (acc * math.cos(th) - G),
                x[5] + t * u[1] / self.j]

    def target(self, x, v):
        t, th = self.tau, x[2]
        thrust = self.c * (v[0] ** 2 + v[1] ** 2)
        torque = self.arm * self.c * (v[0] ** 2 - v[1] ** 2)
        return [x[0] + t * x[3], x[1] + t * x[4], x[2] + t * x[5],
                x[3] - t * thrust / self.mh * math.sin(th + self.alpha),
                x[4] + t * (thrust / self.mh * math.cos(th + self.alpha) - G),
                x[5] + t * torque / self.jh]

    def controller(self, x):
        return [max(-um, min(um, sum(g * v for g, v in zip(row, x))))
                for row, um in zip(self.k, self.u_max)]

    def inverse(self, u):
        thrust = self.mh * (G + u[0] / self.m)
        torque = self.jh * u[1] / self.j
        return [math.sqrt(max(0.0, (thrust + s * torque / self.arm) / (2 * self.c)))
                for s in (1.0, -1.0)]

    def input_set(self):
        """Û: the rotor speeds the inverse needs over all of U, with a margin."""
        speeds = [self.inverse([a * self.u_max[0], b * self.u_max[1]])
                  for a in (-1, 1) for b in (-1, 1)]
        lo = min(min(s) for s in speeds)
        hi = max(max(s) for s in speeds)
        return round2(0.98 * lo, False), round2(1.02 * hi, True)

    def barrier(self, x):
        return sum(x[i] * self.ps[i][j] * x[j] for i in range(6) for j in range(6)) - 1.0

    # --- the job document ------------------------------------------------
    def expressions(self, target):
        acc = "(g + u1/m)"
        if target:
            thrust = "c*(u1^2 + u2^2)/m"
            rows = [f"x4 - tau*{thrust}*sin(x3 + alpha)" if self.alpha else f"x4 - tau*{thrust}*sin(x3)",
                    f"x5 + tau*({thrust}*cos(x3 + alpha) - g)" if self.alpha else f"x5 + tau*({thrust}*cos(x3) - g)",
                    "x6 + tau*arm*c*(u1^2 - u2^2)/J"]
            params = {"tau": self.tau, "g": G, "m": self.mh, "J": self.jh, "c": self.c, "arm": self.arm}
            if self.alpha:
                params["alpha"] = self.alpha
        else:
            rows = [f"x4 - tau*{acc}*sin(x3)", f"x5 + tau*({acc}*cos(x3) - g)", "x6 + tau*u2/J"]
            params = {"tau": self.tau, "g": G, "m": self.m, "J": self.j}
        return {"expressions": ["x1 + tau*x4", "x2 + tau*x5", "x3 + tau*x6"] + rows, "params": params}

    def job(self, name):
        eta = self.eta
        safe = [round2(w * math.sqrt(1 + 2 * eta) * 1.001, True) for w in self.extent]
        state = [round2(1.1 * w, True) for w in self.extent]
        vertex_max = max(self.barrier([(1 if s >> i & 1 else -1) * self.extent[i] for i in range(6)]) + 1
                         for s in range(64))
        scale = 0.9 * math.sqrt((1 - 2 * eta) / vertex_max)
        initial = [round2(scale * w, False) for w in self.extent]
        lo, hi = self.input_set()
        neg = lambda v: [-x for x in v]
        return {
            "name": name,
            "state_set": {"lower": neg(state), "upper": state},
            "initial_set": {"boxes": [{"lower": neg(initial), "upper": initial}]},
            "unsafe_set": {"outside": {"lower": neg(safe), "upper": safe}},
            "source": {
                "dynamics": self.expressions(False),
                "input_set": {"lower": neg(self.u_max), "upper": self.u_max},
                "controller": {"linear": {"gain": self.k}},
            },
            "target": {
                "dynamics": self.expressions(True),
                "input_set": {"lower": [lo, lo], "upper": [hi, hi]},
            },
            "barrier": {"quadratic": {"P": self.ps, "r": 1.0}, "eta": eta, "condition": "invariance"},
            "eps": self.a.eps,
            "figures": {"axes": ["x3", "x6"],
                        "labels": ["px", "pz", "theta", "vx", "vz", "omega"]},
        }

    # --- the prototype ---------------------------------------------------
    def sample_s(self, rng, count):
        """Points of S = {B ≤ 0}: uniform directions, radii towards ∂S."""
        low = cholesky(self.ps_inv)
        out = []
        while len(out) < count:
            z = [rng.gauss(0, 1) for _ in range(6)]
            norm = math.sqrt(sum(v * v for v in z))
            radius = rng.random() ** (1 / 6) if rng.random() < 0.5 else 1 - 1e-3 * rng.random()
            y = [radius * v / norm for v in z]
            out.append([sum(low[i][k] * y[k] for k in range(6)) for i in range(6)])
        return out

    def rise(self, x, v):
        return self.barrier(self.target(x, v)) - self.barrier(self.source(x, self.controller(x)))

    def prototype(self, rng, count=20000):
        lo, hi = self.input_set()
        xs = self.sample_s(rng, count)
        worst_d, inside = 0.0, True
        for x in xs:
            v = self.inverse(self.controller(x))
            inside &= all(lo <= s <= hi for s in v)
            d = max(abs(a - b) for a, b in zip(self.source(x, self.controller(x)), self.target(x, v)))
            worst_d = max(worst_d, d)
        affine = self.best_affine(xs)
        affine_rise = max(self.rise(x, [min(hi, max(lo, sum(g * z for g, z in zip(row, x + [1.0]))))
                                         for row in affine]) for x in xs)
        return {"eta": self.eta, "lambda": self.lam, "inverse_in_U_hat": inside,
                "inverse_max_mismatch": worst_d, "affine_max_rise_over_eta": affine_rise / self.eta,
                "U": self.u_max, "U_hat": [lo, hi]}

    def best_affine(self, xs):
        rows = []
        feats = [x + [1.0] for x in xs]
        ata = [[sum(f[i] * f[j] for f in feats) for j in range(7)] for i in range(7)]
        inv = inverse(ata)
        for out in range(2):
            ys = [self.inverse(self.controller(x))[out] for x in xs]
            aty = [sum(f[i] * y for f, y in zip(feats, ys)) for i in range(7)]
            rows.append([sum(inv[i][j] * aty[j] for j in range(7)) for i in range(7)])
        return rows

    def least_rise(self, x, steps=24, rounds=5):
        """min over v ∈ Û² of the rise at x: a grid, shrunk around its best."""
        lo, hi = self.input_set()
        box = [(lo, hi), (lo, hi)]
        best = (math.inf, None)
        for _ in range(rounds):
            for i in range(steps + 1):
                for j in range(steps + 1):
                    v = [box[k][0] + (box[k][1] - box[k][0]) * t / steps for k, t in ((0, i), (1, j))]
                    best = min(best, (self.rise(x, v), v))
            w = [(b[1] - b[0]) * 2 / steps for b in box]
            box = [(max(lo, c - wk), min(hi, c + wk)) for c, wk in zip(best[1], w)]
        return best[0]

    def least_rise_anywhere(self, rng, count=60):
        """max over sampled states of S (near its boundary) of the least
        rise any input reaches there: a lower bound of what every controller
        must rise somewhere in S."""
        xs = [x for x in self.sample_s(rng, 4 * count) if self.barrier(x) > -0.01][:count]
        return max((self.least_rise(x), x) for x in xs + [[0.0] * 6])


def arguments():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--check", action="store_true", help="print the prototype's figures, write nothing")
    p.add_argument("--out", default=os.path.dirname(os.path.abspath(__file__)))
    p.add_argument("--prefix", default="quadrotor")
    p.add_argument("--m", type=float, default=0.5, help="source mass, kg")
    p.add_argument("--inertia-source", type=float, default=0.01, help="source inertia, kg m²")
    p.add_argument("--mass", type=float, default=1.2, help="target mass ÷ source mass")
    p.add_argument("--inertia", type=float, default=1.3, help="target inertia ÷ source inertia")
    p.add_argument("--c", type=float, default=0.6, help="rotor thrust coefficient, N per speed²")
    p.add_argument("--arm", type=float, default=0.15, help="rotor arm, m")
    p.add_argument("--tilt", type=float, default=4.0, help="the tilted variant's rotor tilt, degrees")
    p.add_argument("--tau", type=float, default=0.05)
    p.add_argument("--angle", type=float, default=0.3, help="the ellipsoid's tilt extent, rad")
    p.add_argument("--q", type=float, nargs=6, default=[1, 1, 1, 1, 1, 1])
    p.add_argument("--r-thrust", type=float, default=1.0)
    p.add_argument("--r-torque", type=float, default=10.0)
    p.add_argument("--eps", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=1)
    return p.parse_args()


def main():
    a = arguments()
    tilt = a.tilt
    results = {}
    for variant, degrees in (("", 0.0), ("-tilted", tilt)):
        a.tilt = degrees
        q = Quadrotor(a)
        q.design()
        name = f"planar quadrotor: thrust and torque -> two rotors c*w^2, mass x{a.mass}, inertia x{a.inertia}"
        if degrees:
            name += f", rotors tilted {degrees} deg"
        rng = random.Random(a.seed)
        figures = q.prototype(rng)
        if degrees:
            rise, at = q.least_rise_anywhere(rng)
            figures["least_rise_over_eta"] = rise / q.eta
            figures["least_rise_at"] = at
        results[a.prefix + variant] = figures
        if not a.check:
            path = os.path.join(a.out, f"{a.prefix}{variant}.json")
            with open(path, "w") as f:
                json.dump(q.job(name), f, indent=2, sort_keys=True)
                f.write("\n")
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
