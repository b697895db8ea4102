"""``-c/--zenoh-config FILE``: zenoh's own configuration under nabrt's keys (issue 16)."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh
from wait_helpers import wait_subscribed, wait_until

from nabrt.common.cli_args import add_config_args, add_zenoh_args, config_from_args
from nabrt.common.config import ConfigError, load_config
from nabrt.common.zenoh_runtime import free_endpoint, load_zenoh_file, open_session, zenoh_config

from zenoh_helpers import Proc

REPO = Path(__file__).resolve().parents[1]


def _get(conf: zenoh.Config, key: str) -> object:
    return json.loads(conf.get_json(key))


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_file_keys_nabrt_does_not_set_take_effect_and_nabrt_keys_win(tmp_path: Path) -> None:
    path = _write(
        tmp_path,
        "z.json5",
        """{
        // zenoh's JSON5: comments and trailing commas
        mode: "peer",
        scouting: { delay: 345, },
        queries_default_timeout: 4321,
        transport: { link: { tx: { lease: 60000 } } },
        connect: { endpoints: ["tcp/127.0.0.1:1"] },
    }""",
    )
    ep = free_endpoint()
    cfg = load_config(
        env={}, overrides={"zenoh.config_file": str(path), "zenoh.connect": [ep], "zenoh.lease_ms": 2500}
    )
    conf = zenoh_config(cfg, "client")
    assert _get(conf, "scouting/delay") == 345
    assert _get(conf, "queries_default_timeout") == 4321
    assert _get(conf, "mode") == "client"  # nabrt's keys are inserted on top of the file
    assert _get(conf, "transport/link/tx/lease") == 2500
    assert _get(conf, "connect/endpoints") == [ep]
    without = zenoh_config(load_config(env={}, overrides={"zenoh.connect": [ep]}), "client")
    assert _get(without, "scouting/delay") != 345


@pytest.mark.parametrize(
    ("text", "name", "expect"),
    [
        ('{ mode: "client", scouting: { multicast: { enabled: false, } \n', "syntax.json5", "line 1, column"),
        ("{ no_such_key: 3 }", "unknown.json5", "unknown field `no_such_key`"),
        ('{ transport: { link: { tx: { lease: "long" } } } }', "type.json5", "line 1, column"),
        ("{}", "conf.txt", "Unsupported file type"),
    ],
)
def test_a_bad_file_is_one_line_naming_it(tmp_path: Path, text: str, name: str, expect: str) -> None:
    path = _write(tmp_path, name, text)
    with pytest.raises(ConfigError) as err:
        load_zenoh_file(path)
    message = str(err.value)
    assert message.startswith(f"zenoh config file {path}: ") and expect in message
    assert "\n" not in message and ".rs:" not in message
    cfg = load_config(env={}, overrides={"zenoh.config_file": str(path)})
    with pytest.raises(ConfigError, match="zenoh config file"):
        zenoh_config(cfg, "client")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"zenoh config file .*nope\.json5: does not exist"):
        load_zenoh_file(tmp_path / "nope.json5")


def test_flag_env_and_toml_set_the_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    good = _write(tmp_path, "good.json5", "{ scouting: { delay: 10 } }")
    parser = argparse.ArgumentParser()
    add_config_args(parser)
    add_zenoh_args(parser)
    monkeypatch.chdir(tmp_path)
    cfg = config_from_args(parser.parse_args(["-c", "good.json5"]))
    assert cfg.zenoh.config_file == str(good)  # made absolute for workers started elsewhere
    assert config_from_args(parser.parse_args(["--zenoh-config", str(good)])).zenoh.config_file == str(good)
    assert load_config(env={"NABRT_ZENOH_CONFIG_FILE": str(good)}).zenoh.config_file == str(good)
    toml = _write(tmp_path, "n.toml", f'[zenoh]\nconfig_file = "{good}"\n')
    assert load_config(toml, env={}).zenoh.config_file == str(good)
    bad = _write(tmp_path, "bad.json5", "{ mode: ")
    with pytest.raises(ConfigError, match="bad.json5"):
        config_from_args(parser.parse_args(["-c", str(bad)]))  # checked when the flags are read


def test_cli_refuses_a_bad_file_in_one_line(tmp_path: Path) -> None:
    bad = _write(tmp_path, "bad.json5", '{ mode: "router",\n  listen: { endpoints: [ }\n}\n')
    proc = subprocess.run(
        [sys.executable, "-m", "nabrt", "router", "-c", str(bad), "--listen", free_endpoint()],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"nabrt: configuration error: zenoh config file {bad}: line 2, column")


@pytest.mark.integration
def test_a_router_process_applies_the_files_access_control(tmp_path: Path) -> None:
    """``nabrt router -c FILE`` (a real process) enforces the file's access_control: a put on a
    denied key does not reach a subscriber, a put on another key does."""
    acl = _write(
        tmp_path,
        "acl.json5",
        json.dumps(
            {
                "access_control": {
                    "enabled": True,
                    "default_permission": "allow",
                    "rules": [
                        {
                            "id": "no-verdicts",
                            "permission": "deny",
                            "flows": ["ingress"],
                            "messages": ["put"],
                            "key_exprs": ["nabrt/*/verdict/**"],
                        }
                    ],
                    "subjects": [{"id": "everyone"}],
                    "policies": [{"rules": ["no-verdicts"], "subjects": ["everyone"]}],
                }
            }
        ),
    )
    ep = free_endpoint()
    router = Proc(
        [sys.executable, "-m", "nabrt", "--log-level", "WARNING", "router", "-c", str(acl), "--listen", ep]
    )
    try:
        router.expect("nabrt router: listening on", 60)
        cfg = load_config(env={}, overrides={"zenoh.connect": [ep]})
        with open_session(cfg, wait_s=10) as sub_s, open_session(cfg, wait_s=10) as pub_s:
            got: list[str] = []
            subs = [
                sub_s.declare_subscriber(k, lambda s: got.append(str(s.key_expr)))
                for k in ("nabrt/*/verdict/**", "nabrt/*/frames/*")
            ]
            wait_subscribed(pub_s, "nabrt/r1/frames/l")
            wait_subscribed(pub_s, "nabrt/r1/verdict/0/l/1/2")  # the forged put would reach it
            pub_s.put("nabrt/r1/verdict/0/l/1/2", b"forged")
            pub_s.put("nabrt/r1/frames/l", b"frame")
            wait_until(lambda: "nabrt/r1/frames/l" in got, 30, "the allowed put")
            time.sleep(0.3)
            assert got == ["nabrt/r1/frames/l"]
            for s in subs:
                s.undeclare()
    finally:
        router.stop()
