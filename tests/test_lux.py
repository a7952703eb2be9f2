"""The shipped Luxembourg scenario (scenarios/lux, networks/lux.*): what the real-city issue asks of it."""

from __future__ import annotations

import json
from pathlib import Path

from cdec_sumo.scenario import load_scenario
from cdec_sumo.sumo.check import ERROR, check_network
from cdec_sumo.sumo.runner import SumoSettings

ROOT = Path(__file__).resolve().parents[1]
LUX = ROOT / "scenarios" / "lux"


def test_lux_is_a_city_of_1000_taxis_over_two_morning_hours_in_16_to_25_zones():
    scen = load_scenario(LUX)
    assert scen.fleet_size >= 1000
    assert scen.horizon * scen.period_s >= 2 * 3600 and 6.0 <= scen.start_hour <= 8.0
    assert 16 <= scen.n_zones <= 25
    settings = SumoSettings.from_scenario(scen)
    assert settings.background is not None and settings.background.vehicles_per_hour > 0


def test_lux_business_zones_are_where_the_centre_is():
    scen = load_scenario(LUX)
    places = json.loads((ROOT / "networks" / "lux.places.json").read_text())
    business = {places[p]["zone"] for p in ("Ville-Haute", "Gare", "Kirchberg")}
    text = (LUX / "scenario.toml").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("business_zones"))
    named = set(json.loads(line.split("=", 1)[1].split("#")[0].strip()))
    assert named == business, (named, business)


def test_lux_network_check_has_no_findings():
    findings = check_network(load_scenario(LUX))
    assert [str(f) for f in findings if f.level == ERROR] == []
