#!/usr/bin/env python3
"""The pendulum target (l = 1.5, m = 1.5) as a black-box simulator.

Speaks the protocol of cbc-transfer's black-box targets: POST /step with
{"x": [[x1, x2], ...], "u": [[u1], ...]} answers 200 {"next": [[...], ...]}.
Standard library only (so it runs wherever Python 3 does).

    python3 examples/simulators/pendulum.py --port 9100
"""

import argparse
import json
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import math

TAU, G, L, M = 0.01, 9.8, 1.5, 1.5


def step(x, u):
    """One step of each state [x1, x2] under its input [u1]."""
    return [
        [x1 + TAU * x2, x2 + G * TAU / L * math.sin(x1 + u1 / (M * L**2))]
        for (x1, x2), (u1,) in zip(x, u)
    ]


class Handler(BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"

    def answer(self, status, body):
        data = json.dumps(body).encode()
        self.send_response(status)
        self.send_header("content-type", "application/json")
        self.send_header("content-length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    def do_POST(self):
        if self.path != "/step":
            return self.answer(404, {"error": "POST /step"})
        try:
            body = json.loads(self.rfile.read(int(self.headers["content-length"])))
            x, u = body["x"], body["u"]
            if len(x) != len(u) or any(len(r) != 2 for r in x) or any(len(r) != 1 for r in u):
                raise ValueError("rows of 2 state and 1 input numbers, as many of each")
            nxt = step(x, u)
        except (KeyError, TypeError, ValueError) as e:
            return self.answer(422, {"error": str(e)})
        self.answer(200, {"next": nxt})

    def log_message(self, *args):
        pass


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=9100)
    args = parser.parse_args()
    server = ThreadingHTTPServer((args.host, args.port), Handler)
    print(f"simulating the pendulum target at http://{args.host}:{server.server_port}/step", flush=True)
    server.serve_forever()


if __name__ == "__main__":
    main()
