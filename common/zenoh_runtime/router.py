"""The router: a Python session in router mode (no zenohd), in a process of its own or embedded."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from nabrt.common.config import Config
from nabrt.common.zenoh_runtime.session import RouterUnreachable, zenoh_config

log = logging.getLogger("nabrt.common.zenoh_runtime")


class EmbeddedRouter:
    """A router-mode session inside this process (the demo, tests): ``with EmbeddedRouter(cfg):``.

    ``listen`` defaults to ``cfg.zenoh.listen``; ``endpoints`` says where clients connect.
    """

    def __init__(
        self, cfg: Config, listen: Iterable[str] | None = None, connect: Iterable[str] | None = None
    ) -> None:
        self.cfg = cfg
        self.endpoints: tuple[str, ...] = tuple(listen) if listen is not None else tuple(cfg.zenoh.listen)
        self._connect = connect
        self.session: zenoh.Session | None = None

    def open(self) -> EmbeddedRouter:
        if self.session is None:
            try:
                self.session = zenoh.open(
                    zenoh_config(self.cfg, "router", listen=self.endpoints, connect=self._connect)
                )
            except zenoh.ZError as exc:
                raise RouterUnreachable(
                    f"cannot start a router on {', '.join(self.endpoints)}: {exc}"
                ) from None
            log.info("embedded zenoh router listening on %s", ", ".join(self.endpoints))
        return self

    def close(self) -> None:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self.session.close()
            self.session = None

    def __enter__(self) -> EmbeddedRouter:
        return self.open()

    def __exit__(self, *exc: Any) -> None:
        self.close()


def run_router(
    cfg: Config, *, stop: threading.Event | None = None, ready: Callable[[], None] | None = None
) -> int:
    """Run a router on ``cfg.zenoh.listen`` until SIGINT/SIGTERM (or ``stop`` is set); returns 0.

    Prints ``nabrt router: listening on <endpoints>`` on stdout once it listens.
    """
    stop = stop or threading.Event()
    previous = install_stop_signals(stop)
    try:
        with EmbeddedRouter(cfg) as router:
            print(f"nabrt router: listening on {' '.join(router.endpoints)}", flush=True)
            if ready is not None:
                ready()
            while not stop.wait(0.5):
                pass
        log.info("router stopped")
        return 0
    finally:
        restore_signals(previous)


def install_stop_signals(stop: threading.Event) -> dict[int, Any]:
    """SIGINT/SIGTERM set ``stop`` (only possible from the main thread; elsewhere a no-op)."""
    previous: dict[int, Any] = {}
    if threading.current_thread() is not threading.main_thread():
        return previous
    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    return previous


def restore_signals(previous: dict[int, Any]) -> None:
    for sig, handler in previous.items():
        with contextlib.suppress(Exception):
            signal.signal(sig, handler)
