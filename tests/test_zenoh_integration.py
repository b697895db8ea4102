"""Real processes: a router (`nabrt router`), a worker Service and a driver client.

Pub/sub and a queryable across processes; the router is SIGKILLed mid-test and restarted on
the same port, and the clients recover by themselves (subscriber, queryable, liveliness).
"""

from __future__ import annotations

import json
import signal
import sys
import time

import pytest

from nabrt.common.zenoh_runtime import free_endpoint

try:
    from tests.zenoh_helpers import Proc, script, start_router
except ImportError:  # tests/ itself on sys.path
    from zenoh_helpers import Proc, script, start_router

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]  # a hang guard; waits poll


def _until(proc: Proc, command: str, prefix: str, ok, timeout_s: float) -> str:
    """Repeat ``command`` until its answer satisfies ``ok`` (returns it) or time runs out."""
    deadline = time.monotonic() + timeout_s
    answer = ""
    while time.monotonic() < deadline:
        answer = proc.send(command, prefix, timeout_s=30.0)
        if ok(answer):
            return answer
        time.sleep(0.1)
    raise AssertionError(f"{command!r}: last answer {answer!r} after {timeout_s} s")


def _put_until_received(driver: Proc, worker: Proc, tag: str, timeout_s: float) -> None:
    """Puts made while links come back may be lost (Zenoh semantics): retry until one arrives."""
    deadline = time.monotonic() + timeout_s
    i = 0
    while time.monotonic() < deadline:
        driver.send(f"put {tag}-{i}", "PUT")
        try:
            worker.expect(f"RECV {tag}-", 0.5)
            return
        except TimeoutError:
            i += 1
    raise AssertionError(f"no {tag} message reached the worker within {timeout_s} s")


def test_router_restart_heals_clients():
    endpoint = free_endpoint()
    procs: list[Proc] = []
    try:
        router = start_router(endpoint)
        procs.append(router)
        # clients started after the router; the worker is a Service (token, stats, queryable)
        worker = Proc(script("worker", endpoint, "A"))
        procs.append(worker)
        driver = Proc(script("driver", endpoint), stdin=True)
        procs.append(driver)
        worker.expect("READY", 120)  # a fresh interpreter; expect fails at once if it exits
        driver.expect("READY", 120)

        # across processes: liveliness, queryable, pub/sub, error replies, stats
        _until(driver, "live", "LIVE", lambda a: a == "LIVE A", 60)
        assert _until(driver, "get hello", "GET", lambda a: a != "GET NoWorker", 60) == "GET A:olleh"
        assert driver.send("get fail", "GET") == "GET RemoteError 500"
        _put_until_received(driver, worker, "m1", 60)
        stats = json.loads(driver.send("stats A", "STATS").split(" ", 1)[1])
        assert stats["service"] == "itest" and stats["worker"] == "A"
        assert stats["endpoints"]["echo"]["requests"] >= 2 and stats["endpoints"]["echo"]["errors"] >= 1
        assert "asked to fail" in stats["last_error"]
        assert stats["counters"]["received"] >= 1

        # kill the router hard: the driver sees no worker and no live tokens
        router.signal(signal.SIGKILL)
        router.wait(30)
        _until(driver, "live", "LIVE", lambda a: a == "LIVE ", 60)
        assert driver.send("get x", "GET") in ("GET NoWorker", "GET QueryTimeout")

        # restart on the same port: everything comes back without restarting the clients
        router2 = start_router(endpoint)
        procs.append(router2)
        t0 = time.monotonic()
        _until(driver, "live", "LIVE", lambda a: a == "LIVE A", 15)
        assert _until(driver, "get again", "GET", lambda a: a == "GET A:niaga", 15) == "GET A:niaga"
        _put_until_received(driver, worker, "m2", 15)
        healed_s = time.monotonic() - t0
        assert healed_s < 15
        assert worker.popen.poll() is None and driver.popen.poll() is None

        # clean shutdown on SIGTERM: exit code 0, token gone at once
        worker.signal(signal.SIGTERM)
        assert worker.wait(60) == 0
        worker.expect("STOPPED", 5)
        _until(driver, "live", "LIVE", lambda a: a == "LIVE ", 5)
        assert driver.send("get y", "GET") == "GET NoWorker"
        assert driver.send("quit", "QUIT") == "QUIT"
        assert driver.wait(60) == 0
        router2.signal(signal.SIGINT)
        assert router2.wait(60) == 0
    finally:
        for p in reversed(procs):
            p.stop()


def test_clients_started_before_the_router_connect_when_it_comes():
    endpoint = free_endpoint()
    procs: list[Proc] = []
    try:
        worker = Proc(script("worker", endpoint, "B"))
        procs.append(worker)
        time.sleep(1.0)  # the scenario itself: a while with no router, in which the worker must keep waiting
        with pytest.raises(TimeoutError):
            worker.expect("READY", 0.5)  # waiting for the router, not failing
        assert worker.popen.poll() is None
        router = start_router(endpoint)
        procs.append(router)
        worker.expect("READY", 120)
        driver = Proc(script("driver", endpoint), stdin=True)
        procs.append(driver)
        driver.expect("READY", 120)
        assert _until(driver, "get abc", "GET", lambda a: a != "GET NoWorker", 60) == "GET B:cba"
    finally:
        for p in reversed(procs):
            p.stop()


def test_service_waiting_for_its_router_stops_on_sigterm():
    worker = Proc(script("worker", free_endpoint(), "C"))
    try:
        time.sleep(1.5)  # the scenario itself: the worker waits for a router that never comes
        assert worker.popen.poll() is None and "READY" not in worker.history
        worker.signal(signal.SIGTERM)
        assert worker.wait(60) == 0
        worker.expect("STOPPED", 5)
    finally:
        worker.stop()


def test_router_refuses_a_taken_port():
    endpoint = free_endpoint()
    first = start_router(endpoint)
    try:
        second = Proc([sys.executable, "-m", "nabrt", "router", "--listen", endpoint])
        try:
            assert second.wait(120) == 1
            assert "cannot start a router" in second.expect("nabrt router:", 5)
        finally:
            second.stop()
    finally:
        first.stop()
