"""Zenoh session settings from CLI flags and files (no session is opened)."""

from __future__ import annotations

import argparse
import json

import pytest

from owdl_mesh.errors import ConfigError
from owdl_mesh.mesh import ZenohOptions, add_zenoh_arguments


def _parse(argv):
    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    return ZenohOptions.from_args(p.parse_args(argv))


def test_flags_map_to_config_paths_in_precedence_order(tmp_path):
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", connect: { endpoints: ["tcp/10.0.0.1:7447"] } }')
    o = _parse(["-c", str(f), "-m", "peer", "-e", "tcp/127.0.0.1:1", "-e", "tcp/127.0.0.1:2",
                "-l", "tcp/127.0.0.1:3", "--no-multicast-scouting",
                "--cfg", 'connect/endpoints:["tcp/127.0.0.1:9"]'])
    conf = o.to_config()
    assert json.loads(conf.get_json("mode")) == "peer"  # flag over file
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:9"]  # --cfg last
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:3"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False


def test_bad_settings_say_what(tmp_path):
    with pytest.raises(ConfigError, match="KEY:VALUE"):
        ZenohOptions(cfg=("no-colon",))
    with pytest.raises(ConfigError, match="mode"):
        ZenohOptions(mode="satellite")
    with pytest.raises(ConfigError, match="does not exist"):
        ZenohOptions(config_file=str(tmp_path / "missing.json5")).to_config()
    with pytest.raises(ConfigError, match="no/such/key"):
        ZenohOptions(cfg=("no/such/key:1",)).to_config()


def test_shipped_multi_machine_configs_parse():
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "examples" / "multi_machine"
    for name in ("teacher.json5", "student.json5", "router.json5"):
        conf = ZenohOptions(config_file=str(root / name)).to_config()
        assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    acl = json.loads(ZenohOptions(config_file=str(root / "teacher.json5")).to_config()
                     .get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"


def test_shared_memory_is_off_unless_asked_for():
    import argparse

    p = argparse.ArgumentParser()
    add_zenoh_arguments(p)
    assert not ZenohOptions.from_args(p.parse_args([])).shared_memory
    assert ZenohOptions.from_args(p.parse_args(["--shared-memory"])).shared_memory
    conf = ZenohOptions().to_config()
    assert conf.get_json("transport/shared_memory/enabled") == "false"
    on = ZenohOptions(cfg=("transport/shared_memory/enabled:true",)).to_config()  # --cfg wins
    assert on.get_json("transport/shared_memory/enabled") == "true"
