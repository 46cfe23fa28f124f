"""Benchmark: the service under load (wrk), next to this machine's HTTP ceiling and to anny.

    .venv/bin/python bench/serve.py [--bundle checkpoints/default] [--duration 10] [--workers 1]

Needs wrk (Debian: `apt-get install wrk`). For each scenario it starts the real service, then
the same uvicorn serving prebuilt bytes of the same size (the HTTP ceiling: what is left is the
model and the encoding), and prints p50/p95/p99 latency and throughput with the ratio. It also
times anny building one body in-process at batch 1 and 64 (what a user would do instead).
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = [  # name, path, body, concurrency
    ("(a) one human, GLB", "/v1/sample", {"what": "human", "seed": 1, "format": "glb"}, 1),
    ("(b) one human, GLB", "/v1/sample", {"what": "human", "seed": 1, "format": "glb"}, 16),
    ("(c) one pose, JSON", "/v1/sample", {"what": "pose", "seed": 1, "format": "json"}, 16),
    ("(d) reconstruct a JSON shape", "/v1/reconstruct", None, 4),
]


def start_server(app: str, port: int, env: dict, workers: int, log: Path) -> subprocess.Popen:
    """uvicorn in the background; its output goes to a file (an unread pipe would fill up with
    the service's access lines and block it)."""
    command = [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port),
               "--no-access-log", "--log-level", "warning", "--workers", str(workers)]
    with open(log, "ab") as output:
        return subprocess.Popen(command, cwd=ROOT, env={**os.environ, **env}, stdout=output,
                                stderr=subprocess.STDOUT)


def wait_for(url: str, seconds: float = 180.0) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                if response.status == 200:
                    return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"{url} did not answer 200 within {seconds} s")


def stop(process: subprocess.Popen) -> None:
    process.terminate()
    try:
        process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()


def post(url: str, body: bytes) -> bytes:
    request = urllib.request.Request(url, data=body, headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=60) as response:
        return response.read()


def wrk(url: str, body_file: Path, concurrency: int, duration: float) -> dict:
    threads = 1 if concurrency == 1 else 2
    result = subprocess.run(
        ["wrk", f"-t{threads}", f"-c{concurrency}", f"-d{int(duration)}s", "--timeout", "30s",
         "-s", str(ROOT / "bench" / "wrk_report.lua"), url],
        env={**os.environ, "BODY_FILE": str(body_file)}, capture_output=True, text=True,
        check=True, timeout=duration + 60)
    report = json.loads(result.stdout.strip().splitlines()[-1])
    report["rps"] = report["requests"] / report["seconds"]
    return report


def memory_mb(pid: int) -> tuple[float, float, float]:
    """(resident, peak resident, proportional) MB of a process and its children (uvicorn
    workers). Resident counts the pages that workers share (torch's code) once per worker;
    proportional (PSS) splits each shared page among its users, so its sum is what they take."""
    children = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True,
                              check=False).stdout.split()
    pids = [pid] + [int(p) for p in children]
    rss = hwm = pss = 0.0
    for p in pids:
        try:
            status = Path(f"/proc/{p}/status").read_text()
            rollup = Path(f"/proc/{p}/smaps_rollup").read_text()
        except OSError:
            continue
        fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
        rss += int(fields["VmRSS"].split()[0]) / 1024
        hwm += int(fields["VmHWM"].split()[0]) / 1024
        pss += sum(int(line.split()[1]) for line in rollup.splitlines()
                   if line.startswith("Pss:")) / 1024
    return rss, hwm, pss


def anny_body_ms() -> dict[int, float]:
    """Milliseconds per body for anny in-process, batch 1 and 64 (after warm-up)."""
    import torch

    from model.data.shapes import ShapeSampler, load_anny

    torch.set_num_threads(2)
    sampler = ShapeSampler(load_anny())
    result = {}
    for batch in (1, 64):
        phenotypes, local = sampler.sample_parameters(batch)
        sampler.bodies(phenotypes, local)
        repeats = 50 if batch == 1 else 5
        start = time.perf_counter()
        for _ in range(repeats):
            sampler.bodies(phenotypes, local)
        result[batch] = (time.perf_counter() - start) / repeats / batch * 1000
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=ROOT / "checkpoints" / "default")
    parser.add_argument("--duration", type=int, default=10, help="seconds per wrk run")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--no-anny", action="store_true")
    args = parser.parse_args()
    if shutil.which("wrk") is None:
        print("wrk not found: apt-get install wrk", file=sys.stderr)
        return 2
    start_load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    base = f"http://127.0.0.1:{args.port}"
    tmp = Path(tempfile.mkdtemp(prefix="dspp-bench-"))
    rows, sizes = [], {}

    service_env = {"DSPP_BUNDLE": str(args.bundle), "DSPP_DEVICE": "cpu"}
    if args.workers > 1:  # the workers' metrics are aggregated, as `python -m service` does
        (tmp / "metrics").mkdir()
        service_env["PROMETHEUS_MULTIPROC_DIR"] = str(tmp / "metrics")
    server = start_server("service.app:app", args.port, service_env, args.workers,
                          tmp / "service.log")
    try:
        wait_for(base + "/readyz")
        shape = json.loads(post(base + "/v1/sample", json.dumps(
            {"what": "shape", "seed": 1, "format": "json"}).encode()))["samples"][0]
        bodies = []
        for i, (name, path, body, concurrency) in enumerate(SCENARIOS):
            body = body or {"what": "shape", "vertices": shape["vertices"]}
            body_file = tmp / f"body{i}.json"
            body_file.write_text(json.dumps(body))
            sizes[i] = len(post(base + path, body_file.read_bytes()))
            bodies.append(body_file)
            rows.append([name, concurrency, wrk(base + path, body_file, concurrency,
                                               args.duration)])
        memory = memory_mb(server.pid)
    finally:
        stop(server)

    for i, (name, _, _, concurrency) in enumerate(SCENARIOS):
        static = start_server("bench.static_app:app", args.port,
                              {"DSPP_STATIC_BYTES": str(sizes[i])}, args.workers,
                              tmp / "static.log")
        try:
            wait_for(base + "/")
            rows[i].append(wrk(base + "/", bodies[i], concurrency, args.duration))
        finally:
            stop(static)

    load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    print(f"service: {args.workers} uvicorn worker(s), wrk for {args.duration:g} s per row; "
          f"server memory {memory[0]:.0f} MB resident ({memory[2]:.0f} MB proportional), "
          f"{memory[1]:.0f} MB peak; load average at the start {start_load}, at the end {load}")
    print(f"| {'scenario':<30} | conc | {'bytes':>9} | p50 ms | p95 ms | p99 ms | {'req/s':>7} "
          f"| ceiling req/s | ratio |")
    print(f"| {'-' * 30} | ---: | {'-' * 8}: | -----: | -----: | -----: | {'-' * 6}: "
          f"| ------------: | ----: |")
    for i, (name, concurrency, real, ceiling) in enumerate(rows):
        bad = real["non_2xx"] + real["socket_errors"]
        note = f" ({bad} errors)" if bad else ""
        print(f"| {name:<30} | {concurrency:>4} | {sizes[i]:>9} | {real['p50_ms']:>6.2f} | "
              f"{real['p95_ms']:>6.2f} | {real['p99_ms']:>6.2f} | {real['rps']:>7.1f} | "
              f"{ceiling['rps']:>13.1f} | {real['rps'] / ceiling['rps']:>5.2f} |{note}")
    if not args.no_anny:
        anny = anny_body_ms()
        print(f"\nbaseline, anny in-process (2 threads): {anny[1]:.2f} ms for one body at batch "
              f"1, {anny[64]:.2f} ms per body at batch 64 (rest vertices only, no encoding)")
        print(f"(a) p50 against anny's single body: {rows[0][2]['p50_ms'] / anny[1]:.2f}x")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
