"""Shared test builders: variants of the shipped scenarios built through the scenario's own dict form
(``scenario_to_dict`` → change → ``scenario_to_toml``), never by editing TOML text with regexes."""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any

from itsobs_mesh.scenario import load_scenario, scenario_from_dict, scenario_to_dict, scenario_to_toml

SCENARIOS = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def scenario_dict(name: str, *, steps: int | None = None, faults: str | list[dict] | None = None) -> dict[str, Any]:
    """The shipped scenario ``name`` as its dict, with ``steps`` and ``faults`` (a list of fault tables, or
    TOML text of ``[[fault]]`` tables; "" for none) replaced when given."""
    d = scenario_to_dict(load_scenario(SCENARIOS / f"{name}.toml"))
    if steps is not None:
        d["scenario"]["steps"] = steps
    if faults is not None:
        tables = tomllib.loads(faults).get("fault", []) if isinstance(faults, str) else list(faults)
        d.pop("fault", None)
        if tables:
            d["fault"] = tables
    return d


def write_scenario(tmp_path: Path, name: str, **changes) -> Path:
    """A variant of the shipped scenario ``name`` (``scenario_dict``'s changes) written to ``tmp_path``,
    checked to load back."""
    d = scenario_dict(name, **changes)
    out = tmp_path / f"{name}-{d['scenario']['steps']}.toml"
    scenario_from_dict(d, str(out))  # a variant that does not load is the test's own bug: say so here
    out.write_text(scenario_to_toml(scenario_from_dict(d, str(out))))
    return out


def traffic_variant(
    tmp_path: Path,
    name: str,
    *,
    steps: int,
    faults: list[dict] | None = None,
    routes: dict[str, str] | None = None,
    vehicles: dict[str, dict[str, str]] | None = None,
) -> Path:
    """A moving-traffic variant of the shipped scenario ``name``: ``steps`` and ``faults`` as in
    ``scenario_dict``, its SUMO routes file rewritten through ElementTree with the ``routes`` added
    (route id -> space-separated edges) and attributes of ``vehicles`` changed (SUMO id -> {attribute: value};
    a vehicle whose depart changes is moved to the end of the file, which SUMO reads in depart order).
    Every path in it is absolute, so the variant can live in ``tmp_path``."""
    import xml.etree.ElementTree as ET

    d = scenario_dict(name, steps=steps, faults=faults if faults is not None else [])
    for key in ("net", "routes"):
        d["traffic"][key] = str((SCENARIOS / d["traffic"][key]).resolve())
    if routes or vehicles:
        tree = ET.parse(d["traffic"]["routes"])
        root = tree.getroot()
        first_vehicle = next(i for i, e in enumerate(root) if e.tag == "vehicle")
        for rid, edges in (routes or {}).items():
            root.insert(first_vehicle, ET.Element("route", {"id": rid, "edges": edges}))
        by_id = {e.get("id"): e for e in root.iter("vehicle")}
        for vid, attrs in (vehicles or {}).items():
            e = by_id[vid]  # a KeyError: the variant names a vehicle the routes do not have
            for k, v in attrs.items():
                e.set(k, v)
            if "depart" in attrs:
                root.remove(e)
                root.append(e)
        out_routes = tmp_path / f"{name}.rou.xml"
        tree.write(out_routes, encoding="UTF-8", xml_declaration=True)
        d["traffic"]["routes"] = str(out_routes)
    out = tmp_path / f"{name}-{steps}.toml"
    out.write_text(scenario_to_toml(scenario_from_dict(d, str(out))))
    return out
