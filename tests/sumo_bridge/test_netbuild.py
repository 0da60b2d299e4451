from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import pytest

from networks import NETWORKS
from sumo_bridge.errors import NetworkError
from sumo_bridge.netbuild import JUNCTION_TYPES, net_file, run_netconvert
from sumo_bridge.routes import load_routes

STOP_DISTANCE_M = 13.89 ** 2 / (2 * 1.5)  # 64.3 m from the speed limit at 1.5 m/s^2


def _body(path) -> str:
    """The net without netconvert's header comment, which records the date and input paths."""
    return re.sub(r"<!--.*?-->", "", path.read_text(), count=1, flags=re.S)


@pytest.mark.parametrize("network", sorted(NETWORKS))
@pytest.mark.parametrize("junction_type", JUNCTION_TYPES)
def test_built_net_has_the_requested_junction_and_long_arms(network, junction_type):
    root = ET.parse(net_file(network, junction_type)).getroot()
    centre = root.find("junction[@id='C']")
    assert centre.get("type") == junction_type != "unregulated"
    for arm in NETWORKS[network].arms:
        lane = root.find(f"edge[@id='{arm}_in']/lane")
        assert float(lane.get("length")) > 1.25 * STOP_DISTANCE_M


def test_rebuild_reproduces_the_cached_net(tmp_path):
    cached = net_file("four_way", "priority")
    again = tmp_path / "again.net.xml"
    run_netconvert("four_way", "priority", again)
    assert _body(again) == _body(cached)


def test_routes_cover_every_origin_destination_pair():
    routes = load_routes(net_file("four_way"), "four_way")
    assert len(routes) == 12
    straight = routes["N_to_S"]
    assert straight.length_m == pytest.approx(200.0) and straight.box_entry_m == pytest.approx(92.8)
    assert len(load_routes(net_file("three_way"), "three_way")) == 6


def test_unknown_network_is_refused():
    with pytest.raises(NetworkError, match="unknown network 'five_way'"):
        net_file("five_way")
