"""owdl_mesh.testing.netem without a network: settings are validated, control requests parsed.

The link itself (TUN devices across namespaces, as root) is exercised by
tests/integration/test_netns.py.
"""

from __future__ import annotations

import math

import pytest

from owdl_mesh.errors import ConfigError
from owdl_mesh.testing import netem


@pytest.mark.parametrize(("field", "value"), [("delay_ms", -1.0), ("delay_ms", math.inf), ("delay_ms", math.nan),
                                              ("loss", 1.5), ("loss", -0.1), ("loss", math.nan)])
def test_impairment_rejects_values_out_of_range(field, value):
    with pytest.raises(ConfigError, match=field):
        netem.Impairment(**{field: value})


@pytest.mark.parametrize(("dev", "addr"), [("", "10.0.0.1"), ("x" * 16, "10.0.0.1"), ("a/b", "10.0.0.1"),
                                           ("tun0", "10.0.0"), ("tun0", "::1"), ("tun0", "host")])
def test_link_end_rejects_bad_names_and_addresses(dev, addr):
    with pytest.raises(ConfigError):
        netem.LinkEnd(netns="ns", dev=dev, addr=addr)


def test_a_link_needs_a_namespace_and_two_distinct_ends():
    a = netem.LinkEnd(netns="", dev="ta", addr="10.0.0.1")
    with pytest.raises(ConfigError, match="namespace"):
        netem.TunLink(a, netem.LinkEnd(netns="", dev="tb", addr="10.0.0.2"))
    with pytest.raises(ConfigError, match="addresses"):
        netem.TunLink(a, netem.LinkEnd(netns="n", dev="tb", addr="10.0.0.1"))
    with pytest.raises(ConfigError, match="device names"):
        netem.TunLink(a, netem.LinkEnd(netns="n", dev="ta", addr="10.0.0.2"))


def test_set_changes_only_the_fields_given_and_control_requests_are_checked():
    link = netem.TunLink(netem.LinkEnd(netns="n", dev="ta", addr="10.0.0.1"),
                         netem.LinkEnd(netns="", dev="tb", addr="10.0.0.2"),
                         impairment=netem.Impairment(delay_ms=50, loss=0.05))
    assert link.set(cut=True) == netem.Impairment(delay_ms=50, loss=0.05, cut=True)
    assert link.set(loss=0.0, cut=False) == netem.Impairment(delay_ms=50)
    assert netem._apply(link, {"delay_ms": 10})["impairment"] == {"delay_ms": 10.0, "loss": 0.0, "cut": False}
    for bad, match in (({"jitter_ms": 5}, "unknown"), ({"cut": "yes"}, "cut"), ({"loss": True}, "loss"),
                       ({"delay_ms": "5"}, "delay_ms"), ({"loss": 3}, "loss")):
        with pytest.raises(ConfigError, match=match):
            netem._apply(link, bad)
    assert link.impairment == netem.Impairment(delay_ms=10)  # a refused request changed nothing


def test_command_line_reports_errors_on_one_line(capsys, tmp_path):
    assert netem.main(["set", "--control", str(tmp_path / "none.sock"), "--cut"]) == 2
    assert netem.main(["link", "--a", "n:10.0.0", "--b", ":10.0.0.2"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("netem: error [netem.unavailable]: no link answers on")
    assert err[1] == "netem: error [config]: addr must be an IPv4 address like 10.99.0.1 (got '10.0.0')"
