"""``nabrt eval --mode services`` and ``nabrt demo``: verify logs through the distributed stack.

:class:`RunningStack` starts the embedded router and one worker of every service as separate
processes (``services.launcher.start_stack``, a fresh interpreter each), waits until every service
is alive (liveliness tokens), replays logs through them (``services.replay.service.Replayer``,
waiting until every pair-step has its verdict), and reads the verdicts back from the verdict store
(``services.verdicts.client.VerdictClient.history``). The predictions and negotiation results the
services publish are recorded on the way (subscribers on the run's ``pred``/``nego`` keys), so the
figures and the closed loop see what the monitors saw. On exit every process it started is stopped.

Configuration reaches the workers as ``--cfg key=value`` for every key that differs from the
defaults, so they open the same BRT cache with the same parameters as this process.
"""

from __future__ import annotations

import json
import logging
import shutil
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any, Sequence

__all__ = ["StackError", "RunningStack", "config_cli_args", "verify_log_services"]

_log = logging.getLogger("nabrt.eval.stack")


class StackError(RuntimeError):
    """The stack did not come up, or a replay did not complete."""


def config_cli_args(cfg: Any) -> list[str]:
    """``--cfg key=value`` for every configuration key whose value differs from the defaults."""
    from nabrt.common.config import Config

    ours, base = cfg.to_dict(), Config().to_dict()
    out: list[str] = []
    for section, values in ours.items():
        for name, value in values.items():
            if base[section][name] == value:
                continue
            text = value if isinstance(value, str) else json.dumps(value)
            out += ["--cfg", f"{section}.{name}={text}"]
    return out


#: stage deadline of an offline evaluation through the services (ms)
OFFLINE_DEADLINE_MS = 60_000

#: services whose absence the arbiter survives (docs/DESIGN.md §2: it degrades, with the reason)
OPTIONAL_SERVICES = frozenset({"predictor", "negotiation"})


def _alive(pid: int) -> bool:
    import os

    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie child still answers kill(0); reap it if it has exited
        done, _ = os.waitpid(int(pid), os.WNOHANG)
        return done == 0
    except ChildProcessError:
        return True


def _tail(path: Path, n: int = 8) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


class RunningStack:
    """Router + one worker per service, for the duration of a ``with`` block."""

    def __init__(self, cfg: Any, workers: int = 1, progress: bool = True, start_timeout_s: float = 120.0,
                 replay_timeout_s: float = 600.0, keep_logs: bool = False, embedded_router: bool = True) -> None:
        self.keep_logs = keep_logs
        self.embedded_router = embedded_router
        self._router: Any = None
        self.base_cfg = cfg
        self.workers = int(workers)
        self.progress = progress
        self.start_timeout_s = start_timeout_s
        self.replay_timeout_s = replay_timeout_s
        self.state_dir: Path | None = None
        self.cfg: Any = None
        self._session: Any = None
        self._started = False

    def _say(self, text: str) -> None:
        if self.progress:
            print(f"[stack] {text}", file=sys.stderr, flush=True)

    def __enter__(self) -> "RunningStack":
        import zenoh

        from nabrt.common import zenoh_runtime as zr
        from nabrt.services.launcher import SERVICES, start_stack

        ep = zr.free_endpoint()
        # An evaluation is offline: the arbiter must wait for every stage as long as it takes (the
        # real-time deadlines would turn a slow machine into degraded verdicts, and the services' answer
        # would then differ from the in-process one). Stage liveness still ends a wait for a dead stage.
        t = self.base_cfg.timeouts
        self.cfg = self.base_cfg.replace({
            "zenoh.connect": [ep], "zenoh.listen": [ep], "zenoh.mode": "client",
            "timeouts.prediction_ms": max(t.prediction_ms, OFFLINE_DEADLINE_MS),
            "timeouts.negotiation_ms": max(t.negotiation_ms, OFFLINE_DEADLINE_MS),
            "timeouts.lookup_ms": max(t.lookup_ms, OFFLINE_DEADLINE_MS)})
        self.state_dir = Path(tempfile.mkdtemp(prefix="nabrt-stack-"))
        if self.embedded_router:  # the router is a router-mode session inside this process
            self._router = zr.EmbeddedRouter(self.cfg, listen=[ep]).open()
            self._say(f"embedded router listening on {ep}")
        try:
            state = start_stack(self.state_dir, self.workers, ep if self.embedded_router else None, ep,
                                config_cli_args(self.cfg))
        except BaseException:
            self.__exit__(None, None, None)
            raise
        self._started = True
        try:
            self._session = zenoh.open(zr.zenoh_config(self.cfg, "client", wait_s=30.0))
            trackers = {s: zr.LivenessTracker(self._session, s) for s in SERVICES}
            t0 = time.monotonic()
            self.missing = []
            for s, tr in trackers.items():
                pids = [w["pid"] for w in state["services"].get(s, [])]
                up = False
                while time.monotonic() - t0 < self.start_timeout_s:
                    if tr.wait_for(lambda w: len(w) >= self.workers, 0.5):
                        up = True
                        break
                    if pids and not any(_alive(p) for p in pids):
                        break  # every worker of this service has exited: it will not come up
                log = self.state_dir / "logs" / f"{s}-0.log"
                if up:
                    self._say(f"{s} up ({time.monotonic() - t0:.1f} s)")
                elif s in OPTIONAL_SERVICES:
                    self.missing.append(s)
                    self._say(f"{s} did NOT come up; its monitors degrade (fail-safe). Its log ends:\n{_tail(log, 3)}")
                else:
                    raise StackError(f"service {s!r} did not come up within {self.start_timeout_s:.0f} s; "
                                     f"its log ends:\n{_tail(log)}")
            for tr in trackers.values():
                tr.close()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: Any) -> None:
        from nabrt.services.launcher import stop_stack

        if self._session is not None:
            try:
                self._session.close()
            except Exception:
                pass
            self._session = None
        if self._started and self.state_dir is not None:
            try:
                stop_stack(self.state_dir)
            except Exception as e:  # never leave processes behind silently
                _log.error("stopping the stack in %s failed: %s", self.state_dir, e)
            self._started = False
        if self._router is not None:
            self._router.close()
            self._router = None
        if self.state_dir is not None:
            if not self.keep_logs:
                shutil.rmtree(self.state_dir, ignore_errors=True)

    def verify_log(self, log: Any, pairs: str | Sequence[tuple[int, int]], cfg: Any = None,
                   t_range_ms: tuple[int, int] | None = None, progress: bool = False) -> Any:
        """Replay ``log`` through the stack and return a ``runner.LogRun`` of its verdicts."""
        from nabrt.common import keys
        from nabrt.common.identity import pair_id
        from nabrt.common.messages import MessageError, NegotiationResult, Prediction
        from nabrt.services.evaluation.runner import LogRun, results_from_verdicts
        from nabrt.services.replay.logic import load_pairs
        from nabrt.services.replay.service import Replayer
        from nabrt.services.verdicts.client import VerdictClient

        if self._session is None:
            raise StackError("the stack is not running")
        pair_list = load_pairs(log, pairs, self.cfg) if isinstance(pairs, str) else [(int(e), int(o)) for e, o in pairs]
        run = "eval" + uuid.uuid4().hex[:8]
        preds: dict[int, dict[int, Any]] = {}
        negos: dict[int, dict[tuple[int, int], Any]] = {}
        lock = threading.Lock()

        def on_pred(sample: Any) -> None:
            try:
                p = Prediction.from_wire(sample.payload.to_bytes())
            except MessageError:
                return
            with lock:
                preds.setdefault(int(p.timestamp_ms), {})[int(p.track_id)] = p

        def on_nego(sample: Any) -> None:
            try:
                n = NegotiationResult.from_wire(sample.payload.to_bytes())
            except MessageError:
                return
            with lock:
                negos.setdefault(int(n.timestamp_ms), {})[(int(n.ego), int(n.other))] = n

        subs = [self._session.declare_subscriber(keys.pred_all(run), on_pred),
                self._session.declare_subscriber(keys.nego_all(run), on_nego)]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=0, unit="frame", desc="replay", file=sys.stderr)

        def on_progress(i: int, total: int, verified: int) -> None:
            if bar is not None:
                bar.total = total
                bar.n = i
                bar.set_postfix(verified=verified, refresh=False)
                bar.refresh()

        t0 = time.perf_counter()
        try:
            rep = Replayer(self._session, self.cfg, log, run, pair_list, t_range_ms=t_range_ms, progress=on_progress)
            result = rep.run_replay(wait=True, wait_timeout_s=self.replay_timeout_s)
        finally:
            if bar is not None:
                bar.close()
        if not result.complete:
            raise StackError(f"replay of {log.name} incomplete: {len(result.missing)} pair-steps without verdicts")
        name = rep.log_name
        # The verdict store is the source; it is read until it holds every verdict the replay saw
        # arrive (the store receives them over the same bus, possibly a little later).
        by_pair: dict[tuple[int, int], list[Any]] = {}
        expected = {pr: len(rep.store.history(name, *pr)) for pr in pair_list}
        with VerdictClient(self.cfg, session=self._session) as client:
            for ego, other in pair_list:
                vs: list[Any] = []
                for _ in range(50):
                    vs = client.history(run, pair_id(name, ego, other))
                    if len(vs) >= expected[(ego, other)]:
                        break
                    time.sleep(0.1)
                if len(vs) < expected[(ego, other)]:
                    raise StackError(f"verdict store holds {len(vs)} of {expected[(ego, other)]} verdicts of "
                                     f"{pair_id(name, ego, other)}")
                if vs:
                    by_pair[(ego, other)] = sorted(vs, key=lambda v: (int(v.timestamp_ms), int(v.seq)))
        wall = time.perf_counter() - t0
        time.sleep(0.05)  # the last stage outputs may still be in flight to our subscribers
        for s in subs:
            try:
                s.undeclare()
            except Exception:
                pass
        results = results_from_verdicts(log, name, pair_list, by_pair)
        return LogRun(log=log, name=name, pairs=pair_list, verdicts=by_pair, results=results,
                      predictions=preds, negotiations=negos, wall_s=wall, pipeline_summary=result.summary)


def verify_log_services(log: Any, pairs: str | Sequence[tuple[int, int]], cfg: Any,
                        t_range_ms: tuple[int, int] | None = None, progress: bool = False) -> Any:
    """One log through a stack started for it (``nabrt eval --mode services`` without a running one)."""
    with RunningStack(cfg, progress=progress) as st:
        return st.verify_log(log, pairs, cfg, t_range_ms=t_range_ms, progress=progress)
