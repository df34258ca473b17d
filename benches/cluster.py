#!/usr/bin/env python3
"""Many processes on one Postgres: jobs per minute with 1, 2 and 3 server
processes, and how long a deployment change takes to reach a control
replica. Not a test (no assertions on time); run by hand:

    cargo build --release && python3 benches/cluster.py [--jobs 6]

Starts a throw-away PostgreSQL cluster (initdb into a temporary directory,
a Unix socket only; as the `postgres` user when run as root) and the real
binary (target/release/cbc-transfer), and removes both at the end. Each
process has one worker and two training threads. On a machine with fewer
cores than processes the figure measures how well the processes share the
cores (and the queue's overhead), not a speed-up: the speed-up needs a host
per process.
"""

import argparse
import glob
import json
import os
import pwd
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "cbc-transfer")


def pg_bin():
    if os.environ.get("CBC_TRANSFER_PG_BIN"):
        return os.environ["CBC_TRANSFER_PG_BIN"]
    found = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                   key=lambda p: int(p.split("/")[4]))
    if not found:
        sys.exit("no PostgreSQL server binaries (apt-get install postgresql)")
    return os.path.dirname(found[-1])


class Cluster:
    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="cbc-pg-bench-")
        self.user = "postgres" if os.geteuid() == 0 else None
        if self.user:
            entry = pwd.getpwnam(self.user)
            os.chown(self.dir, entry.pw_uid, entry.pw_gid)
        self.bin = pg_bin()
        data = os.path.join(self.dir, "data")
        self.run("initdb", "-D", data, "-U", "postgres", "--auth=trust", "--no-sync")
        options = f"-k {self.dir} -c listen_addresses='' -c max_connections=200"
        self.run("pg_ctl", "-D", data, "-l", os.path.join(self.dir, "log"), "-o", options,
                 "-w", "start")

    def run(self, program, *args):
        command = [os.path.join(self.bin, program), *args]
        if self.user:
            command = ["runuser", "-u", self.user, "--", *command]
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL, cwd=self.dir)

    def url(self, database):
        return f"postgres://postgres@localhost/{database}?host={self.dir}"

    def create_database(self, name):
        self.run("createdb", "-h", self.dir, "-U", "postgres", name)
        return self.url(name)

    def stop(self):
        self.run("pg_ctl", "-D", os.path.join(self.dir, "data"), "-m", "fast", "-w", "stop")
        shutil.rmtree(self.dir, ignore_errors=True)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(url, extra=None):
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("CBC_TRANSFER_")}
    env.update({"CBC_TRANSFER_DB": url, "CBC_TRANSFER_BIND": f"127.0.0.1:{port}",
                "CBC_TRANSFER_THREADS": "2", "RUST_LOG": "warn", **(extra or {})})
    child = subprocess.Popen([BIN, "serve"], env=env, stdout=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            request(base + "/healthz")
            return child, base
        except OSError:
            time.sleep(0.05)
    sys.exit("a server did not start")


def request(url, body=None, method=None):
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method,
                                 headers={"content-type": "application/json"})
    try:
        with urllib.request.urlopen(req, timeout=30) as response:
            return response.status, json.loads(response.read() or b"null")
    except urllib.error.HTTPError as error:
        return error.code, json.loads(error.read() or b"null")


def job(index):
    with open(os.path.join(ROOT, "examples", "dc-motor.json")) as f:
        doc = json.load(f)
    doc["name"] = f"bench {index}"
    doc["training"] = {"check_every": 1500, "max_iterations": 6000, "seed": index}
    return doc


def jobs_per_minute(cluster, processes, jobs):
    url = cluster.create_database(f"bench{processes}")
    servers = [start_server(url) for _ in range(processes)]
    try:
        started = time.monotonic()
        ids = [request(servers[i % processes][1] + "/v1/jobs", job(i))[1]["id"]
               for i in range(jobs)]
        base = servers[0][1]
        pending = set(ids)
        while pending:
            time.sleep(0.1)
            for id in list(pending):
                status = request(f"{base}/v1/jobs/{id}")[1]["status"]
                if status not in ("queued", "running"):
                    pending.discard(id)
        minutes = (time.monotonic() - started) / 60
        return jobs / minutes, [request(f"{base}/v1/jobs/{id}")[1]["controller_id"] for id in ids]
    finally:
        for child, _ in servers:
            child.terminate()
            child.wait()


def propagation(cluster, samples):
    url = cluster.create_database("propagation")
    trainer, trainer_base = start_server(url)
    replica, replica_base = start_server(url, {"CBC_TRANSFER_CONTROL_ONLY": "true"})
    try:
        controllers = []
        for i in range(2):
            id = request(trainer_base + "/v1/jobs", job(100 + i))[1]["id"]
            while True:
                view = request(f"{trainer_base}/v1/jobs/{id}")[1]
                if view["status"] not in ("queued", "running"):
                    break
                time.sleep(0.1)
            controllers.append(view["controller_id"])
        delays = []
        for i in range(samples):
            target = controllers[i % 2]
            status, _ = request(f"{trainer_base}/v1/deployments/arm",
                                {"controller_id": target}, "PUT")
            assert status in (200, 201), status
            put_done = time.monotonic()
            while True:
                status, body = request(f"{replica_base}/v1/deployments/arm/control",
                                       {"x": [0.0, 0.0]})
                if status == 200 and body["controller_id"] == target:
                    break
            delays.append(time.monotonic() - put_done)
        return delays
    finally:
        for child in (trainer, replica):
            child.terminate()
            child.wait()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--jobs", type=int, default=6)
    parser.add_argument("--samples", type=int, default=20)
    args = parser.parse_args()
    cluster = Cluster()
    try:
        print(f"{os.cpu_count()} cores; {args.jobs} dc-motor jobs (first check at 1 500 iterations)")
        for processes in (1, 2, 3):
            rate, _ = jobs_per_minute(cluster, processes, args.jobs)
            print(f"{processes} process(es): {rate:.1f} jobs/min")
        delays = sorted(propagation(cluster, args.samples))
        median = delays[len(delays) // 2]
        print(f"deployment change -> replica: median {median * 1000:.1f} ms, "
              f"max {delays[-1] * 1000:.1f} ms over {len(delays)} changes")
    finally:
        cluster.stop()


if __name__ == "__main__":
    main()
