"""``nabrt eval --mode services`` and ``nabrt demo``: verify logs through the distributed stack.

:class:`RunningStack` starts the embedded router and one worker of every service as separate
processes (a ``services.launcher.Stack``, a fresh interpreter each), waits until every service
is alive (liveliness tokens), replays logs through them (``services.replay.service.Replayer``,
waiting until every pair-step has its verdict), and reads the verdicts back from the verdict store
(``services.verdicts.client.VerdictClient.history``). The predictions and negotiation results the
services publish are recorded on the way (subscribers on the run's ``pred``/``nego`` keys), so the
figures and the closed loop see what the monitors saw. On exit every process it started is stopped.

Configuration reaches the workers as ``--cfg key=value`` for every key that differs from the
defaults, so they open the same BRT cache with the same parameters as this process.
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Self

from nabrt.services.launcher import SERVICES, Stack, StackError

if TYPE_CHECKING:
    import zenoh

    from nabrt.common.config import Config
    from nabrt.common.logs import Log
    from nabrt.common.messages import NegotiationResult, Prediction, Verdict
    from nabrt.common.zenoh_runtime import EmbeddedRouter
    from nabrt.services.evaluation.runner import LogRun

__all__ = ["RunningStack", "StackError", "config_cli_args", "verify_log_services"]

_log = logging.getLogger("nabrt.eval.stack")


def config_cli_args(cfg: Config) -> list[str]:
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

#: how long the verdict store may lag behind the verdicts the replay saw (s)
STORE_WAIT_S = 60.0

#: services whose absence the arbiter survives (docs/DESIGN.md §2: it degrades, with the reason)
OPTIONAL_SERVICES = frozenset({"predictor", "negotiation"})


class RunningStack:
    """Router + one worker per service, for the duration of a ``with`` block.

    ``start_timeout_s`` guards against a hung start, not a slow one: a service whose workers have all
    exited fails the start at once (with its log), so the deadline can be generous for a loaded machine
    (five fresh interpreters importing torch)."""

    def __init__(
        self,
        cfg: Config,
        workers: int = 1,
        progress: bool = True,
        start_timeout_s: float = 600.0,
        replay_timeout_s: float = 600.0,
        keep_logs: bool = False,
        embedded_router: bool = True,
    ) -> None:
        self.keep_logs = keep_logs
        self.embedded_router = embedded_router
        self._router: EmbeddedRouter | None = None
        self.base_cfg = cfg
        self.workers = int(workers)
        self.progress = progress
        self.start_timeout_s = start_timeout_s
        self.replay_timeout_s = replay_timeout_s
        self.state_dir: Path | None = None
        self.cfg: Config = cfg
        self.stack: Stack | None = None
        self.missing: list[str] = []
        self._session: zenoh.Session | None = None

    def _say(self, text: str) -> None:
        if self.progress:
            print(f"[stack] {text}", file=sys.stderr, flush=True)

    def __enter__(self) -> Self:
        import zenoh

        from nabrt.common import zenoh_runtime as zr

        ep = zr.free_endpoint()
        # An evaluation is offline: the arbiter must wait for every stage as long as it takes (the
        # real-time deadlines would turn a slow machine into degraded verdicts, and the services' answer
        # would then differ from the in-process one). Stage liveness still ends a wait for a dead stage.
        t = self.base_cfg.timeouts
        self.cfg = self.base_cfg.replace(
            {
                "zenoh.connect": [ep],
                "zenoh.listen": [ep],
                "zenoh.mode": "client",
                "timeouts.prediction_ms": max(t.prediction_ms, OFFLINE_DEADLINE_MS),
                "timeouts.negotiation_ms": max(t.negotiation_ms, OFFLINE_DEADLINE_MS),
                "timeouts.lookup_ms": max(t.lookup_ms, OFFLINE_DEADLINE_MS),
            }
        )
        self.state_dir = Path(tempfile.mkdtemp(prefix="nabrt-stack-"))
        try:
            if self.embedded_router:  # the router is a router-mode session inside this process
                self._router = zr.EmbeddedRouter(self.cfg, listen=[ep]).open()
                self._say(f"embedded router listening on {ep}")
            args = config_cli_args(self.cfg)
            self.stack = Stack(self.state_dir / "logs")
            if not self.embedded_router:
                self.stack.router(ep, extra_args=args)
            expected = self.stack.start_services(ep, self.workers, args)
            self._session = zenoh.open(zr.zenoh_config(self.cfg, "client", wait_s=30.0))
            self.missing = self.stack.wait_alive(
                self._session,
                {s: expected[s] for s in SERVICES},
                self.start_timeout_s,
                optional=OPTIONAL_SERVICES,
                on_up=lambda s, dt: self._say(f"{s} up ({dt:.1f} s)"),
            )
            for s in self.missing:
                self._say(
                    f"{s} did NOT come up; its monitors degrade (fail-safe). Its log ends:\n"
                    f"{self.stack.tail(f'{s}-0', 3)}"
                )
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self._session is not None:
            with contextlib.suppress(Exception):  # closing must not stop the cleanup
                self._session.close()
            self._session = None
        if self.stack is not None:
            try:
                self.stack.stop()
            except Exception as e:
                _log.error("stopping the stack in %s failed: %s", self.state_dir, e)
            self.stack = None
        if self._router is not None:
            self._router.close()
            self._router = None
        if self.state_dir is not None and not self.keep_logs:
            shutil.rmtree(self.state_dir, ignore_errors=True)

    def verify_log(
        self,
        log: Log,
        pairs: str | Sequence[tuple[int, int]],
        cfg: Config | None = None,
        t_range_ms: tuple[int, int] | None = None,
        progress: bool = False,
    ) -> LogRun:
        """Replay ``log`` through the stack and return a ``runner.LogRun`` of its verdicts."""
        from nabrt.common import keys
        from nabrt.common.identity import pair_id
        from nabrt.common.messages import MessageError, NegotiationResult, Prediction, decode, unbatch
        from nabrt.services.evaluation.runner import LogRun
        from nabrt.services.replay.logic import load_pairs
        from nabrt.services.replay.service import Replayer
        from nabrt.services.verdicts.client import VerdictClient

        if self._session is None:
            raise StackError("the stack is not running")
        pair_list = (
            load_pairs(log, pairs, self.cfg)
            if isinstance(pairs, str)
            else [(int(e), int(o)) for e, o in pairs]
        )
        run = "eval" + uuid.uuid4().hex[:8]
        preds: dict[int, dict[int, Prediction]] = {}
        negos: dict[int, dict[tuple[int, int], NegotiationResult]] = {}
        lock = threading.Lock()

        def on_pred(sample: zenoh.Sample) -> None:
            try:
                items = unbatch(decode(sample.payload.to_bytes()))  # PredictionBatch (routed, H3)
            except MessageError:
                return
            with lock:
                for p in items:
                    if isinstance(p, Prediction):
                        preds.setdefault(int(p.timestamp_ms), {})[int(p.track_id)] = p

        def on_nego(sample: zenoh.Sample) -> None:
            try:
                items = unbatch(decode(sample.payload.to_bytes()))  # NegotiationBatch (routed, H3)
            except MessageError:
                return
            with lock:
                for n in items:
                    if isinstance(n, NegotiationResult):
                        negos.setdefault(int(n.timestamp_ms), {})[(int(n.ego), int(n.other))] = n

        subs = [
            self._session.declare_subscriber(keys.pred_all(run), on_pred),
            self._session.declare_subscriber(keys.nego_all(run), on_nego),
        ]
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
            rep = Replayer(
                self._session, self.cfg, log, run, pair_list, t_range_ms=t_range_ms, progress=on_progress
            )
            result = rep.run_replay(wait=True, wait_timeout_s=self.replay_timeout_s)
        finally:
            if bar is not None:
                bar.close()
        if not result.complete:
            from nabrt.services.launcher import services_without_workers

            dead = services_without_workers(self._session, wait_s=1.0)
            raise StackError(
                f"replay of {log.name} incomplete: {len(result.missing)} pair-steps without verdicts"
                + (f" ({result.reason})" if result.reason else "")
                + "; "
                + (f"no live worker of: {', '.join(dead)}" if dead else "every service has a live worker")
            )
        name = rep.log_name
        # The verdict store is the source; it is read until it holds every verdict the replay saw
        # arrive (the store receives them over the same bus, possibly a little later; on a busy machine
        # much later, hence one generous deadline for all pairs rather than a fixed number of tries).
        by_pair: dict[tuple[int, int], list[Verdict]] = {}
        expected = {pr: len(rep.store.history(name, *pr)) for pr in pair_list}
        store_deadline = time.monotonic() + STORE_WAIT_S
        with VerdictClient(self.cfg, session=self._session) as client:
            for ego, other in pair_list:
                while True:
                    vs = client.history(run, pair_id(name, ego, other))
                    if len(vs) >= expected[(ego, other)] or time.monotonic() > store_deadline:
                        break
                    time.sleep(0.1)
                if len(vs) < expected[(ego, other)]:
                    raise StackError(
                        f"verdict store holds {len(vs)} of {expected[(ego, other)]} verdicts of "
                        f"{pair_id(name, ego, other)} after {STORE_WAIT_S:.0f} s"
                    )
                if vs:
                    by_pair[(ego, other)] = sorted(vs, key=lambda v: (int(v.timestamp_ms), int(v.seq)))
        wall = time.perf_counter() - t0
        time.sleep(0.05)  # the last stage outputs may still be in flight to our subscribers
        for s in subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        return LogRun.from_verdicts(
            log,
            name,
            pair_list,
            by_pair,
            predictions=preds,
            negotiations=negos,
            wall_s=wall,
            pipeline_summary=result.summary,
        )


def verify_log_services(
    log: Log,
    pairs: str | Sequence[tuple[int, int]],
    cfg: Config,
    t_range_ms: tuple[int, int] | None = None,
    progress: bool = False,
) -> LogRun:
    """One log through a stack started for it (``nabrt eval --mode services`` without a running one)."""
    with RunningStack(cfg, progress=progress) as st:
        return st.verify_log(log, pairs, cfg, t_range_ms=t_range_ms, progress=progress)
