"""The simulator protocol of cbc-transfer's black-box systems, standard library only.

A simulator is one function `step(x, u) -> next` for one state `x` (a list of
n numbers) and its input `u` (a list of m numbers). `serve` answers

    POST /step  {"x": [[x_1..x_n], ...], "u": [[u_1..u_m], ...]}
    200         {"next": [[...n numbers...], ...]}        (one row per state, in order)

and a malformed request with 422. Four switches make a simulator misbehave
on purpose, so that a client's retries and failure handling can be tried
against a real process:

    --fail-every K     answer 503 to every K-th request
    --slow             answer slowly: 2 % of requests wait 1 s, the others 10 ms
                       (a p99 of 1 s)
    --nan-above V      answer NaN for the first coordinate of every state whose
                       first coordinate exceeds V
    --drift D          add D to the first coordinate of every next state (a
                       system other than the one its controller was made for)

The first line printed is `... at http://HOST:PORT/step` (`--port 0` picks a
free port).
"""

import argparse
import json
import math
import random
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


def serve(description, step, n, m):
    """Parse the command line and answer the protocol for `step` until killed."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=9100)
    parser.add_argument("--fail-every", type=int, default=0)
    parser.add_argument("--slow", action="store_true")
    parser.add_argument("--nan-above", type=float, default=None)
    parser.add_argument("--drift", type=float, default=0.0)
    args = parser.parse_args()
    lock = threading.Lock()
    counter = {"requests": 0}
    delays = random.Random(7)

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
            length = int(self.headers.get("content-length", 0))
            raw = self.rfile.read(length)
            if self.path != "/step":
                return self.answer(404, {"error": "POST /step"})
            with lock:
                counter["requests"] += 1
                number = counter["requests"]
                delay = (1.0 if delays.random() < 0.02 else 0.01) if args.slow else 0.0
            if args.fail_every and number % args.fail_every == 0:
                return self.answer(503, {"error": f"request {number}: busy (on purpose)"})
            if delay:
                time.sleep(delay)
            try:
                body = json.loads(raw)
                x, u = body["x"], body["u"]
                if len(x) != len(u):
                    raise ValueError(f"{len(x)} states but {len(u)} inputs")
                for i, (xi, ui) in enumerate(zip(x, u)):
                    if len(xi) != n or len(ui) != m:
                        raise ValueError(f"row {i}: a state has {n} numbers and an input {m}")
                nxt = [step(xi, ui) for xi, ui in zip(x, u)]
            except (KeyError, TypeError, ValueError) as e:
                return self.answer(422, {"error": str(e)})
            for row in nxt:
                row[0] += args.drift
            if args.nan_above is not None:
                for xi, row in zip(x, nxt):
                    if xi[0] > args.nan_above:
                        row[0] = math.nan
            self.answer(200, {"next": nxt})

        def log_message(self, *args):
            pass

    class Server(ThreadingHTTPServer):
        def handle_error(self, request, client_address):
            pass  # a client that hung up (after a failed answer, say) is not news

    server = Server((args.host, args.port), Handler)
    print(f"{description} at http://{args.host}:{server.server_port}/step", flush=True)
    server.serve_forever()
