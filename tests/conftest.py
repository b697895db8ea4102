"""Shared fixtures and markers of the test suite.

- ``python -m pytest -q`` runs everything; ``-m "not slow"`` is the quick loop (a few minutes: no
  test over about ten seconds); ``-m "not integration"`` leaves out every test that runs a Zenoh
  router or service processes.
- ``--reverse`` runs the collected tests in reverse order: a test that passes only after another one
  reads state it did not create (``python -m pytest --reverse tests/test_x.py``).
- The BRT caches are built once per session and shared: ``tiny_cache`` (float32 storage, the
  brt_cache tests), ``services_brt`` (the services and pipeline tests), ``eval_brt_dir`` (the demo
  profile: the evaluation and demo tests); ``loopback_cfg`` makes a configuration on a fresh
  loopback endpoint. Waiting for a condition: ``wait_helpers.wait_until``.

Each fixture creates what it returns; a test never relies on another test having run first.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    from nabrt.common.config import Config

MARKERS = (
    "slow: over about ten seconds on a two-core machine, or shares a fixture that is (the stack tests); "
    "-m 'not slow' is the quick loop",
    "integration: runs a Zenoh router or service processes (services, stacks, the demo)",
    "crosscheck: needs the crosscheck extra (hj-reachability, jax)",
)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--reverse",
        action="store_true",
        default=False,
        help="run the collected tests in reverse order (finds order dependence)",
    )


def pytest_configure(config: pytest.Config) -> None:
    for line in MARKERS:
        config.addinivalue_line("markers", line)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--reverse"):
        items.reverse()


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory: pytest.TempPathFactory) -> tuple[Config, Path]:
    """(cfg, directory) of a built tiny cache (``brt_helpers.TINY``, float32 storage)."""
    from nabrt.brt_cache.cache import ensure_cache

    from brt_helpers import tiny_config

    root = tmp_path_factory.mktemp("brt_tiny")
    cfg = tiny_config(root, **{"cache.store_dtype": "float32"})
    return cfg, ensure_cache(cfg, progress=False)


@pytest.fixture(scope="session")
def services_brt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The directory holding the tiny BRT cache (default storage) the services tests use."""
    from nabrt.brt_cache.cache import ensure_cache

    from brt_helpers import tiny_config

    root = tmp_path_factory.mktemp("services_brt")
    ensure_cache(tiny_config(root), progress=False)
    return root


@pytest.fixture(scope="session")
def eval_brt_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of the demo-profile BRT cache of the evaluation and demo tests, built once here (the
    longest build of the suite), so no test's time depends on whether another one ran first."""
    from nabrt.brt_cache.cache import ensure_cache

    from eval_helpers import TEST_CACHE_OVERRIDES, eval_config, shared_cache_dir

    root = shared_cache_dir(tmp_path_factory)
    ensure_cache(eval_config(root, **TEST_CACHE_OVERRIDES), progress=False)
    return root


@pytest.fixture(scope="session")
def loopback_cfg() -> Callable[..., Config]:
    """``make(**overrides)``: a configuration on a fresh loopback endpoint (connect = listen), quick
    reconnects (50 ms), 16 shards; ``overrides`` are dotted keys (``make(**{"service.n_shards": 8})``)."""
    from nabrt.common.config import load_config
    from nabrt.common.zenoh_runtime import free_endpoint

    def make(**overrides: Any) -> Config:
        ep = free_endpoint()
        base = {
            "zenoh.connect": [ep],
            "zenoh.listen": [ep],
            "zenoh.retry_period_ms": 50,
            "service.n_shards": 16,
        }
        return load_config(env={}, overrides={**base, **overrides})

    return make
