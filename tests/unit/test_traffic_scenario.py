"""Traffic scenarios: parsing, the clear one-line errors (CLI exit 2), and the model world unchanged."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

from itsobs_mesh.cli import main
from itsobs_mesh.scenario import ScenarioError, load_scenario, parse_scenario, scenario_to_toml

ROOT = Path(__file__).resolve().parents[2]
SUMO = ROOT / "deploy" / "sumo" / "merge"
MERGE = ROOT / "deploy" / "scenarios" / "highway-merge.toml"


def write(tmp_path: Path, radio="range = 150.0", hdv_sumo="hv0", sensor_range=", range = 60.0", net="merge.net.xml"):
    for f in ("merge.net.xml", "merge.rou.xml"):
        shutil.copy(SUMO / f, tmp_path / f)
    text = f"""
[scenario]
name = "tiny-merge"
steps = 40
dt = 0.05
[model]
kind = "singer"
tau = 1.0
sigma_a = 1.5
[traffic]
kind = "sumo"
net = "{net}"
routes = "merge.rou.xml"
start = 10.0
[radio]
{radio}
[[hdv]]
id = "h1"
sumo_id = "{hdv_sumo}"
[[hdv]]
id = "h2"
sumo_id = "hv1"
[[av]]
id = "a"
sumo_id = "av0"
sensors = [{{ hdv = "*", measure = "position", sigma = 0.5{sensor_range} }}]
[[av]]
id = "b"
sumo_id = "av1"
sensors = [{{ hdv = "*", measure = "position", sigma = 0.5, range = 60.0 }}]
"""
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def cli_error(capsys, path) -> str:
    rc = main(["simulate", str(path), "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("error: "), err
    return err[0]


def test_the_contract_fields_are_read(tmp_path):
    s = load_scenario(write(tmp_path))
    assert s.traffic.kind == "sumo" and s.traffic.start == 10.0
    assert Path(s.traffic.net) == tmp_path / "merge.net.xml"
    assert s.radio.range == 150.0 and s.radio.reliable_range == 150.0
    assert s.hdvs[0].sumo_id == "hv0" and s.avs[1].sumo_id == "av1"
    sensor = s.avs[0].sensors[0]
    assert sensor.hdv == "*" and sensor.range == 60.0 and sensor.indices == (4, 5)
    assert s.sensing() == {"h1": (), "h2": ()}  # range sensors: who reads whom changes with the traffic
    again = parse_scenario(scenario_to_toml(s), s.source)
    assert again == s


def test_model_scenarios_are_unchanged():
    s = load_scenario(ROOT / "deploy" / "scenarios" / "paper-fig1.toml")
    assert s.traffic.kind == "model" and s.radio is None
    assert all(a.sumo_id is None for a in s.avs)


def test_shipped_traffic_scenarios_load():
    for name, n_av, n_hdv in (("highway-merge", 10, 20), ("dense-32", 32, 16)):
        s = load_scenario(ROOT / "deploy" / "scenarios" / f"{name}.toml")
        assert (len(s.avs), len(s.hdvs)) == (n_av, n_hdv)
        assert s.steps * s.dt == pytest.approx(80.0)


def test_missing_sumo_file_names_file_and_field(tmp_path, capsys):
    p = write(tmp_path, net="nowhere.net.xml")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    assert exc.value.field == "traffic.net" and "nowhere.net.xml" in exc.value.detail
    line = cli_error(capsys, p)
    assert str(p) in line and "traffic.net" in line


def test_sumo_id_that_never_appears(tmp_path, capsys):
    p = write(tmp_path, hdv_sumo="ghost7")
    line = cli_error(capsys, p)
    assert "hdv[0].sumo_id" in line and "ghost7" in line and "never appears" in line


@pytest.mark.parametrize(
    ("radio", "sensor", "field"),
    [
        ("range = 0.0", ", range = 60.0", "radio.range"),
        ("range = -5.0", ", range = 60.0", "radio.range"),
        ("range = 100.0", ", range = 0", "av[0].sensors[0].range"),
        ("range = 100.0, reliable_range = 200.0", ", range = 60.0", "radio.reliable_range"),
        ("range = 100.0, delivery_at_range = 1.5", ", range = 60.0", "radio.delivery_at_range"),
        ("", ", range = 60.0", "radio.range"),
        ("range = 100.0", "", "av[0].sensors[0].range"),
    ],
)
def test_bad_ranges(tmp_path, capsys, radio, sensor, field):
    radio = radio.replace(", ", "\n")
    p = write(tmp_path, radio=radio, sensor_range=sensor)
    line = cli_error(capsys, p)
    assert f": {field}: " in line


def test_range_sensors_and_radio_need_traffic(tmp_path):
    base = (ROOT / "deploy" / "scenarios" / "paper-fig1.toml").read_text()
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(base + "\n[radio]\nrange = 100.0\n", "x.toml")
    assert exc.value.field == "radio"
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(base.replace("[scenario]", '[traffic]\nkind = "model"\nnet = "x"\n[scenario]'), "x.toml")
    assert exc.value.field == "traffic.net"


@pytest.mark.parametrize("text", ["<net><edge id='broken'", "<net><edge id='x'/></net>", "<routes/>"])
def test_a_broken_network_is_one_line(tmp_path, capsys, text):
    p = write(tmp_path)
    (tmp_path / "merge.net.xml").write_text(text)
    line = cli_error(capsys, p)
    assert "traffic.net" in line and "SUMO network" in line


def test_a_sumo_error_is_one_line(tmp_path, capsys):
    p = write(tmp_path)
    rou = tmp_path / "merge.rou.xml"
    rou.write_text(rou.read_text().replace('edges="ramp accel main_out"', 'edges="nowhere accel main_out"'))
    line = cli_error(capsys, p)
    assert "traffic.routes" in line and "SUMO cannot run" in line and "nowhere" in line


def test_without_libsumo_one_line_says_what_to_install(tmp_path, capsys, monkeypatch):
    p = write(tmp_path)
    monkeypatch.setitem(sys.modules, "libsumo", None)  # import libsumo raises ImportError
    line = cli_error(capsys, p)
    assert "traffic.kind" in line and "pip install 'itsobs-mesh[traffic]'" in line


@pytest.mark.parametrize("command", ["analyze", "design"])  # `run` runs moving traffic (test_traffic_runtime.py)
def test_commands_of_the_fixed_network_refuse_moving_traffic_in_one_line(capsys, command):
    assert main([command, str(MERGE)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{MERGE}: traffic.kind: `{command}`" in err[0]


def test_a_sumocfg_names_net_and_routes(tmp_path, capsys):
    p = write(tmp_path)
    (tmp_path / "road.sumocfg").write_text(
        '<configuration><input><net-file value="merge.net.xml"/><route-files value="merge.rou.xml"/></input>'
        "</configuration>"
    )
    text = p.read_text().replace('net = "merge.net.xml"\nroutes = "merge.rou.xml"', 'config = "road.sumocfg"')
    p.write_text(text)
    s = load_scenario(p)
    assert Path(s.traffic.routes) == tmp_path / "merge.rou.xml"
    (tmp_path / "road.sumocfg").write_text(
        '<configuration><input><net-file value="gone.net.xml"/></input></configuration>'
    )
    line = cli_error(capsys, p)
    assert "traffic.config" in line and "gone.net.xml" in line


def test_a_model_without_full_rank_process_noise_is_one_line(tmp_path, capsys):
    p = write(tmp_path)
    p.write_text(p.read_text().replace('kind = "singer"\ntau = 1.0\nsigma_a = 1.5', 'kind = "nca-paper"'))
    line = cli_error(capsys, p)
    assert ": model.kind: " in line and "full-rank" in line


def test_link_faults_on_moving_traffic_name_any_two_avs(tmp_path):
    """Without [network] links the radio may link any two AVs, so a link fault may name any pair (a live
    one too: ``fault_arcs``); with links, only those."""
    from itsobs_mesh.runtime import codec
    from itsobs_mesh.runtime.fault_wire import FaultRequestError, fault_from_control

    p = write(tmp_path)
    p.write_text(p.read_text() + '[[fault]]\nat = 5\nkind = "link-down"\nlink = ["a", "b"]\n')
    s = load_scenario(p)
    assert s.fault_arcs() == {("a", "b"), ("b", "a")} and s.faults[0].link == ("a", "b")
    f = fault_from_control(codec.Control("link-down", {"link": ["b", "a"]}), s, 7)
    assert f.at == 7 and f.link == ("b", "a")
    with pytest.raises(FaultRequestError, match="unknown AV 'z'"):
        fault_from_control(codec.Control("link-down", {"link": ["a", "z"]}), s, 7)
    model = load_scenario(ROOT / "deploy" / "scenarios" / "paper-fig1.toml")
    with pytest.raises(FaultRequestError, match="no link b -> d"):
        fault_from_control(codec.Control("link-down", {"link": ["b", "d"]}), model, 7)
