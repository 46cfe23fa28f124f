"""Benchmark: the service under load (wrk), next to this machine's HTTP ceiling and to anny.

    .venv/bin/python bench/serve.py [--bundle checkpoints/default] [--duration 5] \
        [--workers 1,2] [--compare /work/main]

Needs wrk (Debian: `apt-get install wrk`). For each number of workers it starts the real service of
every checkout (this one, and `--compare`'s, e.g. the code before a change) side by side, runs the
scenarios below on them in turn, scenario by scenario, then on each a burst of 16 concurrent
count=64 requests while it samples every worker's memory and times /healthz. Taking turns keeps each
comparison within a minute: this shared host's speed drifts (a GLB human in-process took 4.5 ms,
then 8.3 ms ten minutes later, with nothing else running here). The same uvicorn serving prebuilt
bytes of the same sizes gives the HTTP ceiling, and anny building bodies in-process at batch 1 and
64 the baseline a user would reach for instead. It ends with the targets of issue 16, (a)-(f), as
ratios measured in this run.
"""

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HUMAN = {"what": "human", "seed": 1, "format": "glb"}
SCENARIOS = [  # key, name, path, body, concurrency
    ("a", "(a) one human, GLB", "/v1/sample", HUMAN, 1),
    ("b", "(b) one human, GLB", "/v1/sample", HUMAN, 16),
    ("c", "(c) one pose, JSON", "/v1/sample", {"what": "pose", "seed": 1, "format": "json"}, 16),
    ("d", "(d) bulk count=64, GLB", "/v1/sample", {**HUMAN, "count": 64}, 1),
    ("r", "reconstruct a JSON shape", "/v1/reconstruct", None, 4),
]
BURST = {**HUMAN, "count": 64}


def start_server(app: str, port: int, env: dict, workers: int, log: Path,
                 root: Path = ROOT) -> subprocess.Popen:
    """uvicorn in the background, importing the app from the checkout `root`; its output goes
    to a file (an unread pipe would fill up with the service's access lines and block it)."""
    command = [sys.executable, "-m", "uvicorn", app, "--host", "127.0.0.1", "--port", str(port),
               "--no-access-log", "--log-level", "warning", "--workers", str(workers)]
    env = {**os.environ, **env, "PYTHONPATH": str(root)}
    with open(log, "ab") as output:
        return subprocess.Popen(command, cwd=root, env=env, stdout=output,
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


def worker_pids(pid: int) -> list[int]:
    """The processes that serve: uvicorn's workers, or the server itself with one worker."""
    children = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True,
                              check=False).stdout.split()
    workers = [int(p) for p in children if "resource_tracker" not in _cmdline(int(p))
               and ("uvicorn" in _cmdline(int(p)) or "multiprocessing" in _cmdline(int(p)))]
    return workers or [pid]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds the processes have used (all their threads): steadier than
    wall time on a shared machine, whose other tenants' work shows as waiting, not as ours."""
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def resident_mb(pid: int) -> tuple[float, float]:
    """(resident, peak resident) MB of one process."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0.0, 0.0
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024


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


def get_ms(url: str) -> float:
    start = time.perf_counter()
    with urllib.request.urlopen(url, timeout=30) as response:
        response.read()
    return (time.perf_counter() - start) * 1000


def burst(base: str, pid: int, body_file: Path, duration: float) -> dict:
    """16 concurrent count=64 GLB requests for `duration` s; meanwhile each worker's resident
    memory is sampled and /healthz timed every 0.1 s."""
    pids = worker_pids(pid)
    idle = max(resident_mb(p)[0] for p in pids)
    peak, health, done = [0.0], [], threading.Event()

    def watch():
        while not done.is_set():
            peak[0] = max(peak[0], max(resident_mb(p)[0] for p in pids))
            try:
                health.append(get_ms(base + "/healthz"))
            except OSError:
                health.append(float("inf"))
            time.sleep(0.1)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        report = wrk(base + "/v1/sample", body_file, 16, duration)
    finally:
        done.set()
        watcher.join()
    time.sleep(1.0)
    after = max(resident_mb(p)[0] for p in pids)
    return {"idle_mb": idle, "peak_mb": peak[0], "after_mb": after,
            "healthz_p50_ms": statistics.median(health) if health else float("nan"),
            "healthz_max_ms": max(health) if health else float("nan"),
            "rps": report["rps"], "errors": report["non_2xx"] + report["socket_errors"],
            "workers": len(pids)}


def start_service(root: Path, workers: int, port: int, args, tmp: Path) -> subprocess.Popen:
    """The service of checkout `root` on `port`, answering /readyz."""
    env = {"DSPP_BUNDLE": str(args.bundle), "DSPP_DEVICE": "cpu"}
    if workers > 1:  # the workers' metrics are aggregated, as `python -m service` does
        metrics = tmp / f"metrics-{port}-{workers}"
        metrics.mkdir()
        env["PROMETHEUS_MULTIPROC_DIR"] = str(metrics)
    server = start_server("service.app:app", port, env, workers, tmp / f"service-{port}.log",
                          root)
    try:
        wait_for(f"http://127.0.0.1:{port}/readyz")
    except BaseException:
        stop(server)
        raise
    return server


def run_scenario(server: subprocess.Popen, port: int, key: str, args, tmp: Path,
                 bodies: dict, sizes: dict) -> dict:
    """One scenario's wrk run against a running service, with the server's CPU per request."""
    base = f"http://127.0.0.1:{port}"
    _, _, path, body, concurrency = next(s for s in SCENARIOS if s[0] == key)
    if key not in bodies:
        if body is None:
            shape = json.loads(post(base + "/v1/sample", json.dumps(
                {"what": "shape", "seed": 1, "format": "json"}).encode()))["samples"][0]
            body = {"what": "shape", "vertices": shape["vertices"]}
        bodies[key] = tmp / f"body-{key}.json"
        bodies[key].write_text(json.dumps(body))
    sizes.setdefault(key, len(post(base + path, bodies[key].read_bytes())))
    pids = sorted({server.pid, *worker_pids(server.pid)})
    cpu = cpu_seconds(pids)
    duration = args.duration * (2 if key == "d" else 1)  # a few 64-body answers
    row = wrk(base + path, bodies[key], concurrency, duration)
    row["cpu_ms"] = (cpu_seconds(pids) - cpu) / max(row["requests"], 1) * 1000
    return row


def run_services(roots: list[Path], workers: int, args, tmp: Path, bodies: dict,
                 sizes: dict) -> list[dict]:
    """Every scenario and the burst against the service of each checkout, all of them running
    at once (an idle one takes no CPU) and taking turns scenario by scenario, the order
    reversed every other scenario: on a shared host whose speed drifts by minutes, each
    comparison is then made within a minute."""
    servers, results = [], [{} for _ in roots]
    try:
        for k, root in enumerate(roots):
            servers.append(start_service(root, workers, args.port + k, args, tmp))
        time.sleep(2.0 if workers > 1 else 0.0)  # the other workers finish loading
        for turn, (key, *_) in enumerate(SCENARIOS):
            order = range(len(roots)) if turn % 2 == 0 else reversed(range(len(roots)))
            for k in order:
                results[k][key] = run_scenario(servers[k], args.port + k, key, args, tmp,
                                               bodies, sizes)
        if workers <= args.burst_workers:
            burst_file = tmp / "burst.json"
            burst_file.write_text(json.dumps(BURST))
            for k, server in enumerate(servers):
                results[k]["burst"] = burst(f"http://127.0.0.1:{args.port + k}", server.pid,
                                            burst_file, args.duration)
        for k, server in enumerate(servers):
            results[k]["memory"] = memory_mb(server.pid)
    finally:
        for server in servers:
            stop(server)
    return results


def run_ceiling(workers: int, args, tmp: Path, bodies: dict, sizes: dict) -> dict:
    base = f"http://127.0.0.1:{args.port}"
    rows = {}
    for key, _, _, _, concurrency in SCENARIOS:
        static = start_server("bench.static_app:app", args.port,
                              {"DSPP_STATIC_BYTES": str(sizes[key])}, workers,
                              tmp / "static.log")
        try:
            wait_for(base + "/")
            rows[key] = wrk(base + "/", bodies[key], concurrency, args.duration)
        finally:
            stop(static)
    return rows


def print_table(label: str, workers: int, rows: dict, ceiling: dict, sizes: dict) -> None:
    memory = rows["memory"]
    print(f"\n{label}, {workers} uvicorn worker(s): server memory {memory[0]:.0f} MB resident "
          f"({memory[2]:.0f} MB proportional), {memory[1]:.0f} MB peak")
    print(f"| {'scenario':<30} | conc | {'bytes':>9} | p50 ms | p95 ms | p99 ms | {'req/s':>7} "
          f"| bodies/s | server CPU ms/req | ceiling req/s | ratio |")
    print(f"| {'-' * 30} | ---: | {'-' * 8}: | -----: | -----: | -----: | {'-' * 6}: "
          f"| -------: | ----------------: | ------------: | ----: |")
    for key, name, _, body, concurrency in SCENARIOS:
        real, top = rows[key], ceiling[key]
        bad = real["non_2xx"] + real["socket_errors"]
        note = f" ({bad} errors)" if bad else ""
        bodies = real["rps"] * ((body or {}).get("count", 1))
        print(f"| {name:<30} | {concurrency:>4} | {sizes[key]:>9} | {real['p50_ms']:>6.2f} | "
              f"{real['p95_ms']:>6.2f} | {real['p99_ms']:>6.2f} | {real['rps']:>7.1f} | "
              f"{bodies:>8.0f} | {real['cpu_ms']:>17.2f} | {top['rps']:>13.1f} | "
              f"{real['rps'] / top['rps']:>5.2f} |{note}")
    if "burst" in rows:
        b = rows["burst"]
        print(f"burst, 16 concurrent count=64 GLB: {b['rps'] * 64:.0f} bodies/s "
              f"({b['errors']} non-2xx), per worker resident {b['idle_mb']:.0f} MB before, "
              f"{b['peak_mb']:.0f} MB peak, {b['after_mb']:.0f} MB after; /healthz meanwhile "
              f"p50 {b['healthz_p50_ms']:.1f} ms, max {b['healthz_max_ms']:.1f} ms")


def print_targets(label: str, results: dict, anny: dict | None) -> None:
    """Issue 16's targets (a)-(f) for one checkout, with every worker count measured."""
    print(f"\ntargets of issue 16, {label}:")
    for workers, rows in results.items():
        a, b, c, d = (rows[k] for k in "abcd")
        line = [f"  {workers} worker(s):"]
        if anny:
            line.append(f"(a) c=1 p50 {a['p50_ms']:.2f} ms = {a['p50_ms'] / anny[1]:.2f}x anny's "
                        f"single body (<= 0.5x);")
        line.append(f"(b) {b['rps']:.0f} GLB humans/s at c=16 (>= 800);")
        line.append(f"(c) {c['rps']:.0f} pose JSON/s at c=16 (>= 4,000);")
        bulk = d["rps"] * 64
        line.append(f"(d) bulk {bulk:.0f} bodies/s = {1000 / max(bulk, 1e-9):.2f} ms a body "
                    "(>= 1,500)")
        if anny:
            line.append(f"= {bulk / (1000 / anny[64]):.2f}x anny's batch-64 throughput (>= 0.5x);")
        if "burst" in rows:
            burst = rows["burst"]
            line.append(f"(e) per worker {burst['idle_mb']:.0f} MB idle after the scenarios, "
                        f"{burst['after_mb']:.0f} MB after the burst (<= 600), "
                        f"{burst['peak_mb']:.0f} MB under it (<= 1,200); /healthz max "
                        f"{burst['healthz_max_ms']:.0f} ms (< 100);")
        print(" ".join(line))
    print("  (f) same seed, same bytes in any batch: tests/test_batching.py")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=ROOT / "checkpoints" / "default")
    parser.add_argument("--duration", type=int, default=5, help="seconds per wrk run")
    parser.add_argument("--workers", default="1,2", help="worker counts, comma-separated")
    parser.add_argument("--compare", type=Path, action="append", default=[],
                        help="another checkout to bench in the same run (e.g. main)")
    parser.add_argument("--burst-workers", type=int, default=2,
                        help="run the count=64 burst up to this many workers")
    parser.add_argument("--port", type=int, default=8765)
    parser.add_argument("--no-anny", action="store_true")
    args = parser.parse_args()
    args.bundle = args.bundle.resolve()
    if shutil.which("wrk") is None:
        print("wrk not found: apt-get install wrk", file=sys.stderr)
        return 2
    start_load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    tmp = Path(tempfile.mkdtemp(prefix="dspp-bench-"))
    worker_counts = [int(w) for w in args.workers.split(",")]
    bodies, sizes, ceilings = {}, {}, {}
    checkouts = [("this checkout", ROOT)] + [(str(path), path.resolve()) for path in args.compare]
    results = {label: {} for label, _ in checkouts}
    for workers in worker_counts:
        rows = run_services([root for _, root in checkouts], workers, args, tmp, bodies, sizes)
        for (label, _), row in zip(checkouts, rows, strict=True):
            results[label][workers] = row
    for workers in worker_counts:
        ceilings[workers] = run_ceiling(workers, args, tmp, bodies, sizes)
    anny = None if args.no_anny else anny_body_ms()
    load = ", ".join(f"{value:.2f}" for value in os.getloadavg())
    print(f"wrk for {args.duration:g} s per row; load average at the start {start_load}, at "
          f"the end {load}; bytes are this checkout's answers")
    for label, _ in checkouts:
        for workers in worker_counts:
            print_table(label, workers, results[label][workers], ceilings[workers], sizes)
    if anny:
        print(f"\nbaseline, anny in-process (2 threads): {anny[1]:.2f} ms for one body at batch "
              f"1, {anny[64]:.2f} ms per body at batch 64 (rest vertices only, no encoding)")
    for label, _ in checkouts:
        print_targets(label, results[label], anny)
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
