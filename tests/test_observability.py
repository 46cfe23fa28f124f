"""Metrics for real: the service with two worker processes, a real Prometheus server scraping it
with the committed config, and the Grafana dashboard's expressions against both."""

import json
import re
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

# from tests/, on sys.path
from servers import (
    ROOT,
    prometheus,
    query,
    service,
    wait_until,
    wait_until_every_worker_loaded,
    worker_values,
)

BUNDLE = ROOT / "checkpoints" / "default"
PROMETHEUS_CONFIG = ROOT / "deploy" / "prometheus" / "prometheus.yml"
DASHBOARD = ROOT / "deploy" / "grafana" / "dashboards" / "dspp.json"
REQUESTS = "dspp_http_request_duration_seconds_count"
DESIGN_METRICS = ("dspp_http_request_duration_seconds", "dspp_inference_seconds",
                  "dspp_encode_seconds", "dspp_batch_size", "dspp_model_info")


def scrape(url: str) -> list:
    response = httpx.get(f"{url}/metrics", timeout=10)
    assert response.status_code == 200
    return list(text_string_to_metric_families(response.text))


def total(url: str, name: str, **labels: str) -> float:
    """The sum of the samples called name with these labels in one scrape of /metrics."""
    return sum(s.value for family in scrape(url) for s in family.samples
               if s.name == name and labels.items() <= s.labels.items())


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory):
    """The service with DSPP_WORKERS=2, once both workers have loaded the bundle."""
    with service(tmp_path_factory.mktemp("two-workers"), workers=2, bundle=BUNDLE) as server:
        wait_until_every_worker_loaded(server, 2)
        yield server


def get_status(url: str) -> int:
    return httpx.get(url, timeout=30).status_code  # a connection of its own: any worker


@pytest.mark.slow
def test_two_workers_count_every_request_once(two_workers):
    url, metrics_dir = two_workers.url, two_workers.metrics_dir
    served_before = worker_values(metrics_dir, "histogram", REQUESTS, route="/healthz")
    total_before = total(url, REQUESTS, route="/healthz")
    sent = 0
    with ThreadPoolExecutor(4) as pool:
        # The kernel hands each new connection to either worker: keep going until both served.
        while sent < 400:
            assert set(pool.map(get_status, [f"{url}/healthz"] * 20)) == {200}
            sent += 20
            served = worker_values(metrics_dir, "histogram", REQUESTS, route="/healthz")
            if sum(n > served_before.get(pid, 0) for pid, n in served.items()) == 2:
                break
    per_worker = {pid: n - served_before.get(pid, 0) for pid, n in served.items()}
    assert len(per_worker) == 2 and all(n > 0 for n in per_worker.values()), per_worker
    assert sum(per_worker.values()) == sent
    assert total(url, REQUESTS, route="/healthz") - total_before == sent

    batches_before = total(url, "dspp_batch_size_count"), total(url, "dspp_batch_size_sum")
    body = {"what": "pose", "count": 3, "seed": 1, "format": "json"}
    for _ in range(6):
        assert httpx.post(f"{url}/v1/sample", json=body, timeout=60).status_code == 200
    assert total(url, "dspp_batch_size_count") - batches_before[0] == 6
    assert total(url, "dspp_batch_size_sum") - batches_before[1] == 18


@pytest.mark.slow
def test_the_model_info_is_one_series_across_workers(two_workers):
    [family] = [f for f in scrape(two_workers.url) if f.name == "dspp_model_info"]
    [info] = family.samples
    assert info.value == 1 and set(info.labels) == {"bundle_id", "device"}
    assert info.labels["bundle_id"].startswith("dspp-") and info.labels["device"] == "cpu"


# --- the Grafana dashboard -----------------------------------------------------------------

LABEL_LISTS = re.compile(r"\b(?:by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)")
KEYWORDS = {"and", "or", "unless", "bool"}


def metric_names(expr: str) -> set[str]:
    """The metric names a PromQL expression reads: identifiers other than functions, keywords,
    label names and what is inside strings, label matchers and range brackets."""
    expr = re.sub(r'"(?:[^"\\]|\\.)*"', '""', expr)
    expr = re.sub(r"\boffset\s+-?\w+", "", expr)
    expr = LABEL_LISTS.sub("", re.sub(r"\[[^\]]*\]", "", re.sub(r"\{[^}]*\}", "", expr)))
    return {m.group() for m in re.finditer(r"[A-Za-z_:][A-Za-z0-9_:]*", expr)
            if m.group() not in KEYWORDS and not expr[m.end():].lstrip().startswith("(")}


def dashboard_expressions() -> list[str]:
    dashboard = json.loads(DASHBOARD.read_text())
    return [t["expr"] for panel in dashboard["panels"] for t in panel.get("targets", [])]


def test_metric_names_of_promql():
    assert metric_names('histogram_quantile(0.95, sum by (le, route) (rate(a_bucket{status=~"4.."}'
                        '[$__rate_interval])))') == {"a_bucket"}
    assert metric_names("sum(rate(a_sum[5m])) / on (op) sum(b_count offset 1m)") == {"a_sum",
                                                                                     "b_count"}


@pytest.mark.slow
def test_the_dashboard_reads_only_metrics_the_service_exports(two_workers):
    exported = {s.name for family in scrape(two_workers.url) for s in family.samples}
    read = set()
    for expr in dashboard_expressions():
        names = metric_names(expr)
        assert names and names <= exported, (expr, names - exported)
        read |= names
    for metric in DESIGN_METRICS:  # the dashboard shows every metric of DESIGN.md
        assert any(name.startswith(metric) for name in read), metric


# --- a real Prometheus ---------------------------------------------------------------------

@pytest.mark.slow
def test_a_real_prometheus_scrapes_the_service(two_workers, tmp_path):
    url = two_workers.url
    with prometheus(PROMETHEUS_CONFIG, "dspp", url.removeprefix("http://"), tmp_path) as prom:
        for body in ({"what": "human", "seed": 3, "format": "glb"},
                     {"what": "pose", "count": 2, "seed": 3, "format": "json"}):
            assert httpx.post(f"{url}/v1/sample", json=body, timeout=60).status_code == 200
        assert httpx.post(f"{url}/v1/sample", json={"count": 0}, timeout=60).status_code == 422
        expected = total(url, REQUESTS, route="/v1/sample")
        assert expected >= 3

        def scraped():
            result = query(prom, f'sum({REQUESTS}{{job="dspp", route="/v1/sample"}})')
            return result and float(result[0]["value"][1]) == expected

        wait_until(scraped, 30, f"Prometheus reporting {expected:g} requests to /v1/sample")
        [up] = query(prom, 'up{job="dspp"}')
        assert up["value"][1] == "1"

        # Every dashboard expression parses and evaluates to data in a real Prometheus.
        for expr in dashboard_expressions():
            instant = expr.replace("$__rate_interval", "30s")
            wait_until(partial(query, prom, instant), 20, f"data for {instant}")
