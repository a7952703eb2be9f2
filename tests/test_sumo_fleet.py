"""Tests for ``Fleet.unstick`` in real libsumo: a vehicle SUMO would teleport is helped on its way.

The network is netgenerate's two-lane grid; the situation is the one found on Luxembourg (a
taxi whose pickup lies just behind a left turn into a lane that stays full): the left turn
from B0B1 reaches only the left lane of B1A1, and a car standing at the start of that lane
blocks it. Without help SUMO teleports the waiting vehicle after 300 s.
"""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from cdec_sumo.sumo.fleet import Fleet
from cdec_sumo.sumo.network import sumo_binary
from cdec_sumo.sumo.runner import SumoRunner

ROUTES = """<routes>
    <vType id="car" vClass="passenger"/>
    <vehicle id="blocker" type="car" depart="0" departLane="1" departPos="1">
        <route edges="B1A1 A1A0"/>
        <stop lane="B1A1_1" startPos="0" endPos="8" duration="5000"/>
    </vehicle>
    <vehicle id="v" type="car" depart="5" departLane="best">
        <route edges="B0B1 B1A1 A1A0"/>
        <stop lane="B1A1_0" endPos="150" duration="5"/>
    </vehicle>
</routes>
"""


@pytest.fixture(scope="module")
def net(tmp_path_factory):
    path = tmp_path_factory.mktemp("net") / "g2.net.xml"
    subprocess.run([str(sumo_binary("netgenerate")), "--grid", "--grid.number", "3", "--grid.length", "200",
                    "--default.lanenumber", "2", "--no-warnings", "true", "-o", str(path)],
                   check=True, capture_output=True)
    return path


def _run(net, tmp_path, helped: bool) -> dict:
    routes = tmp_path / "routes.xml"
    routes.write_text(ROUTES)
    seen: dict = dict(stopped_at=None, teleported=False, edges=[])
    with SumoRunner(net, [routes], tmp_path, "u" if helped else "n", seed=1) as run:
        api = run.api
        # the situation this test is about, as netgenerate builds it
        assert [link[0] for link in api.lane.getLinks("B0B1_1") if link[0].startswith("B1A1")] == ["B1A1_1"]
        fleet = Fleet(api, [], np.zeros(0, int), None, np.random.default_rng(0))
        for step in range(900):
            if helped and step % 10 == 0:
                fleet.unstick()
            run.step()
            seen["teleported"] |= "v" in api.simulation.getStartingTeleportIDList()
            if "v" in api.vehicle.getIDList():
                edge = api.vehicle.getRoadID("v")
                if not edge.startswith(":") and (not seen["edges"] or seen["edges"][-1] != edge):
                    seen["edges"].append(edge)
                if api.vehicle.isStopped("v") and seen["stopped_at"] is None:
                    seen["stopped_at"] = api.vehicle.getLaneID("v")
        seen["unstuck"] = fleet.stats.unstuck
    return seen


def test_a_vehicle_whose_turn_stays_blocked_goes_round_the_block_to_its_stop(net, tmp_path):
    alone = _run(net, tmp_path, helped=False)
    assert alone["teleported"], "the blocked turn no longer blocks: this test tests nothing"
    seen = _run(net, tmp_path, helped=True)
    assert not seen["teleported"]
    assert seen["unstuck"] >= 1
    assert seen["stopped_at"] == "B1A1_0"  # it kept its stop, reached from another side
    assert seen["edges"][:2] == ["B0B1", "B1B2"] and "B1A1" in seen["edges"]
