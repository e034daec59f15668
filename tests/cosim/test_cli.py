from pathlib import Path

import pytest

from cosim.cli import main

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"


@pytest.mark.parametrize("name", ["intersection", "highway", "urban_grid"])
def test_validate_prints_a_summary(name, capsys):
    assert main(["validate", str(SCENARIOS / f"{name}.yaml")]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{name}:") and "57600 rays" in out and "70 m" in out


@pytest.mark.parametrize("text, fragment", [
    ("name: x\nagents: {comm_range: 70}\n", "agents.comm_range: 70 has no unit"),
    ("name: x\nlidar: {beamz: 3}\n", "lidar.beamz: unknown key"),
    ("name: x\ntraffic: {cav_share: 2}\n", "traffic.cav_share: 2 is above"),
    ("name: [x\n", "not valid YAML"),
])
def test_bad_file_gives_one_line_and_exit_2(tmp_path, capsys, text, fragment):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    assert main(["validate", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and fragment in err


def test_bad_override_gives_exit_2(capsys):
    assert main(["validate", str(SCENARIOS / "intersection.yaml"), "--set", "seed=-1"]) == 2
    assert "seed" in capsys.readouterr().err
