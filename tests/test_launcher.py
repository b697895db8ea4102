"""services.launcher: the one stack manager (processes, liveliness, logs on failure, stopping)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from wait_helpers import wait_until

from nabrt.services.launcher import Stack, StackError, pid_alive, read_state, stop_stack

pytestmark = pytest.mark.integration


def test_pid_alive_reaps_an_exited_child_and_knows_a_running_one():
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert pid_alive(p.pid)
    finally:
        p.kill()
    wait_until(lambda: not pid_alive(p.pid), what="the killed child to read as gone")  # pid_alive reaps it
    assert not pid_alive(p.pid)
    assert pid_alive(os.getpid())


def test_a_worker_that_exits_fails_the_wait_at_once_with_its_log(tmp_path, loopback_cfg):
    """A service whose every worker has exited is not waited for until the deadline: the error comes as
    soon as the process is gone and carries the end of its log."""
    from nabrt.common import zenoh_runtime as zr

    cfg = loopback_cfg()
    ep = cfg.zenoh.listen[0]
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as session, Stack(tmp_path) as stack:
        stack.worker("verdicts", "verdicts-0", [ep], ["--cfg", "nosuch.key=1"])
        with pytest.raises(StackError, match="verdicts-0") as e:
            stack.wait_alive(session, {"verdicts": {"verdicts-0"}}, timeout_s=300)
        assert "every worker exited" in str(e.value) and "unknown config key" in str(e.value)
        assert stack.exited() == {"verdicts-0": 2}
        with pytest.raises(StackError, match="processes exited"):
            stack.check_running()
        # an optional service that does not come up is reported, not raised
        missing = stack.wait_alive(session, {"verdicts": {"verdicts-0"}}, 300, optional={"verdicts"})
        assert missing == ["verdicts"]


def test_started_worker_is_alive_restartable_and_stopped(tmp_path, loopback_cfg):
    from nabrt.common import zenoh_runtime as zr

    cfg = loopback_cfg()
    ep = cfg.zenoh.listen[0]
    with zr.EmbeddedRouter(cfg), zr.open_session(cfg) as session:
        stack = Stack(tmp_path / "logs")
        try:
            ups: list[str] = []
            stack.worker("verdicts", "verdicts-0", [ep])
            assert (
                stack.wait_alive(
                    session, {"verdicts": ["verdicts-0"]}, 300, on_up=lambda s, dt: ups.append(s)
                )
                == []
            )
            assert ups == ["verdicts"]
            with pytest.raises(StackError, match="still running"):
                stack.worker("verdicts", "verdicts-0", [ep])
            # the killed worker's token must be gone before the restart: else wait_alive sees the old
            # token, and the stop below may reach the new process before it handles SIGTERM (exit -15)
            tracker = zr.LivenessTracker(session, "verdicts")
            try:
                assert stack.kill("verdicts-0") != 0  # SIGKILL
                assert tracker.wait_for(lambda ws: "verdicts-0" not in ws, 60), "the killed token stayed"
            finally:
                tracker.close()
            stack.worker("verdicts", "verdicts-0", [ep])  # the same name again, appending to its log
            stack.wait_alive(session, {"verdicts": ["verdicts-0"]}, 300)
            state = stack.state(ep)
            assert state["router"] is None
            assert [w["worker"] for w in state["services"]["verdicts"]] == ["verdicts-0"]
        finally:
            result = stack.stop()
        assert result == {"verdicts-0": "stopped"}  # SIGTERM sufficed
        assert stack.exited() == {"verdicts-0": 0}
        assert (tmp_path / "logs" / "verdicts-0.log").exists()


def test_stop_stack_refuses_a_missing_or_bad_state_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="no stack was started"):
        stop_stack(tmp_path)
    (tmp_path / "processes.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a processes.json"):
        read_state(tmp_path)
    (tmp_path / "processes.json").write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        read_state(tmp_path)


def test_endpoint_in_use_sees_a_listening_port():
    import socket

    from nabrt.services.launcher import endpoint_in_use

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        port = sock.getsockname()[1]
        assert "in use" in (endpoint_in_use(f"tcp/127.0.0.1:{port}") or "")
        assert "in use" in (endpoint_in_use(f"tls/127.0.0.1:{port}") or "")
    assert endpoint_in_use(f"tcp/127.0.0.1:{port}") is None  # closed: free again
    assert endpoint_in_use("unixsock-stream//tmp/x") is None  # not checked
    assert "no port" in (endpoint_in_use("tcp/127.0.0.1:x") or "")


def test_supervisor_restarts_an_exiting_worker_with_back_off(tmp_path):
    """A worker that exits at once (a bad configuration key) is started again after 0.2, 0.4, 0.8 s:
    the delays double; processes.json lists the latest pid, the supervisor and the restarts."""
    import json
    import threading
    import time

    from nabrt.services.launcher import StackSpec, Supervisor

    spec = StackSpec(tmp_path, 1, router="tcp/127.0.0.1:9", services=("verdicts",))
    stack = Stack(tmp_path / "logs")
    stack.worker("verdicts", "verdicts-0", [spec.endpoint], ["--cfg", "nosuch.key=1"])
    sup = Supervisor(stack, spec, backoff_s=(0.2, 5.0, 60.0), poll_s=0.02)
    stop = threading.Event()
    starts: list[float] = []
    orig = stack.restart

    def restart(name):
        starts.append(time.monotonic())
        return orig(name)

    stack.restart = restart  # type: ignore[method-assign]
    t = threading.Thread(target=sup.run, args=(stop,), daemon=True)
    t.start()
    try:
        wait_until(lambda: len(starts) >= 3, 120, "three restarts")
    finally:
        stop.set()
        t.join(30)
    assert sup.restarts["verdicts-0"] >= 3
    assert sup._delay["verdicts-0"] >= 0.8
    doc = json.loads((tmp_path / "processes.json").read_text())
    assert doc["supervisor"] == os.getpid() and doc["restarts"]["verdicts-0"] >= 3
    assert doc["services"]["verdicts"][0]["pid"] == stack.procs["verdicts-0"].pid
    assert stack.exited()  # run() stopped the stack on the way out
