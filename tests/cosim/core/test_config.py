from pathlib import Path

import pytest
import yaml

from cosim.core.config import load_scenario, parse_override
from cosim.core.errors import ConfigError

SCENARIOS = sorted(Path(__file__).resolve().parents[3].joinpath("scenarios").glob("*.yaml"))
BASE = {"name": "t", "agents": {"comm_range": "70m"}, "lidar": {"beams": 32}}


def _write(tmp_path, data) -> Path:
    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(data) if not isinstance(data, str) else data)
    return path


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenarios_validate(path):
    scenario = load_scenario(path)
    assert scenario.agents.comm_range_m == 70.0
    assert scenario.agents.max_agents == 5
    assert scenario.frame_rate_hz == 10.0


def test_intersection_matches_the_design():
    s = load_scenario(Path(SCENARIOS[0]).parent / "intersection.yaml")
    assert s.network.kind == "intersection" and s.network.lanes == 2
    assert s.network.arm_length_m == 200.0 and s.network.buildings
    assert set(s.traffic.mix) == {"car", "van", "truck", "bus"}
    assert s.lidar.rays == 57_600


@pytest.mark.parametrize("patch, path, fragment", [
    ({"agents": {"comm_rnage": "70m"}}, "agents.comm_rnage", "unknown key"),
    ({"agnets": {}}, "agnets", "unknown key"),
    ({"agents": {"comm_range": 70}}, "agents.comm_range", "no unit"),
    ({"agents": {"comm_range": "70 furlongs"}}, "agents.comm_range", "accepted units"),
    ({"agents": {"comm_range": "-5m"}}, "agents.comm_range", "minimum"),
    ({"agents": {"max_agents": 2.5}}, "agents.max_agents", "integer"),
    ({"agents": {"max_agents": 0}}, "agents.max_agents", "minimum"),
    ({"lidar": {"beams": "many"}}, "lidar.beams", "integer"),
    ({"lidar": {"fov_down": "20deg", "fov_up": "10deg"}}, "lidar.fov_down", "below fov_up"),
    ({"network": {"kind": "roundabout"}}, "network.kind", "one of"),
    ({"network": {"buildings": "yes"}}, "network.buildings", "true or false"),
    ({"traffic": {"mix": {"tank": 1.0}}}, "traffic.mix.tank", "unknown vehicle class"),
    ({"traffic": {"mix": {"car": 0.0}}}, "traffic.mix", "add up"),
    ({"traffic": {"cav_share": 1.5}}, "traffic.cav_share", "maximum"),
    ({"frame_rate": "10"}, "frame_rate", "no unit"),
    ({"model": {"detection_threshold": 1.5}}, "model.detection_threshold", "maximum"),
    ({"evaluation": {"iou_thresholds": [0.5, 1.2]}}, "evaluation.iou_thresholds", "between"),
])
def test_bad_values_name_file_and_key(tmp_path, patch, path, fragment):
    data = {**BASE}
    for key, value in patch.items():
        data[key] = {**data.get(key, {}), **value} if isinstance(value, dict) else value
    file = _write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_scenario(file)
    assert info.value.path == path
    assert str(file) in str(info.value) and fragment in str(info.value)


@pytest.mark.parametrize("text, fragment", [
    ("name: [unclosed", "not valid YAML"),
    ("- a\n- b\n", "mapping"),
    ("seed: 1\n", "required"),
])
def test_malformed_files(tmp_path, text, fragment):
    with pytest.raises(ConfigError, match=fragment):
        load_scenario(_write(tmp_path, text))


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "nope.yaml")


def test_overrides_are_validated_like_the_file(tmp_path):
    file = _write(tmp_path, BASE)
    key, value = parse_override("agents.comm_range=50m")
    assert load_scenario(file, {key: value}).agents.comm_range_m == 50.0
    with pytest.raises(ConfigError) as info:
        load_scenario(file, dict([parse_override("agents.range=50m")]))
    assert info.value.path == "agents.range"


def test_content_hash_ignores_source_but_not_values(tmp_path):
    a = load_scenario(_write(tmp_path, BASE))
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(BASE))
    assert load_scenario(other).content_hash == a.content_hash
    assert load_scenario(other, {"seed": 3}).content_hash != a.content_hash


@pytest.mark.parametrize("rate, budget, frame_rate", [
    ("5Mbps", "0.5Mb", "10Hz"), ("5Mbps", "0.25Mb", "20Hz"), ("512kbps", "64kb", "8Hz"),
])
def test_a_rate_budget_is_the_rate_over_the_frame_rate(tmp_path, rate, budget, frame_rate):
    file = _write(tmp_path, {**BASE, "frame_rate": frame_rate, "run": {"budget": rate}})
    by_rate = load_scenario(file).run.budget_bits
    by_size = load_scenario(file, {"run.budget": budget}).run.budget_bits
    assert by_rate == pytest.approx(by_size) and by_size > 0
    assert load_scenario(file, {"run.budget": "64KB"}).run.budget_bits == 512_000


@pytest.mark.parametrize("budget, fragment", [
    ("-1Mb", "minimum"), ("-1Mbps", "minimum"), ("5 parsecs", "not a bandwidth"),
    (5, "not a bandwidth"),
])
def test_a_bad_budget_names_the_key(tmp_path, budget, fragment):
    with pytest.raises(ConfigError) as info:
        load_scenario(_write(tmp_path, BASE), {"run.budget": budget})
    assert info.value.path == "run.budget" and fragment in str(info.value)


def test_loading_a_scenario_imports_neither_numba_nor_the_wire():
    # the configuration layer knows no byte layout: the MTU check is the wire's
    # (cosim.wire.check_codec), and numba costs over a second to import
    import subprocess
    import sys

    code = ("import sys; from cosim.core.config import load_scenario; "
            f"load_scenario({str(SCENARIOS[0])!r}); "
            "print(sorted(m for m in ('numba', 'cosim.wire') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(__file__).resolve().parents[3])
    assert out.stdout.strip() == "[]"
