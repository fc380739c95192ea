from pathlib import Path

import pytest

from adaptive_mpc.scenario import ScenarioError, load_scenario, resolve_scenario_path

URBAN = resolve_scenario_path("urban")


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = URBAN.read_text()
    assert old in text, f"fixture text {old!r} not in urban.toml"
    p = tmp_path / "variant.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_urban_loads_with_hash(urban):
    scenario, digest = load_scenario("urban")
    assert scenario.id == "urban" and len(digest) == 64
    assert load_scenario(URBAN)[1] == digest


@pytest.mark.parametrize(
    "old, new, fragments",
    [
        ('{ type = "arc", radius_m = 60.0, angle_deg = 90.0 }', '{ type = "arc", radius_m = -60.0, angle_deg = 90.0 }',
         ["road.segments.1.arc.radius_m", "greater than 0"]),
        ('{ type = "straight", length_m = 185.0 }', '{ type = "straight", length_m = 150.0 }',
         ["road", "do not form a closed loop", "35.000 m"]),
        ('{ type = "straight", length_m = 185.0 }', '{ type = "straigth", length_m = 185.0 }',
         ["road.segments.0", "straigth"]),
        ('kmh = 30.0', 'kmh = "thirty"', ["speed_limits.1.kmh"]),
        ('horizon_steps = 20', 'horizon_steps = 10', ["controller", "at least 2 s"]),
        ('solver = "rti-gn-qrqp"', 'solver = "snopt"', ["controller", "'snopt'"]),
        ('default_theta = [1.0, -1.0, 0.0, 0.0, 1.0]', 'default_theta = [1.0, -1.0, 0.0, 0.0, 9.0]',
         ["controller", "theta[4]", "outside [-3, 4]"]),
        ('e_lat_max_m = 1.5', 'e_lat_max = 1.5', ["simulation.e_lat_max", "Extra inputs"]),
        ('from_m = 300.0', 'from_m = 1300.0\nfrom_m = 3.0', ["not valid TOML"]),
    ],
)
def test_malformed_scenario_names_the_field(tmp_path, old, new, fragments):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(_variant(tmp_path, old, new))
    msg = str(exc.value)
    for frag in fragments:
        assert frag in msg, msg


def test_missing_section_is_named(tmp_path):
    text = URBAN.read_text()
    head, _, tail = text.partition("[controller]")
    p = tmp_path / "nocontroller.toml"
    p.write_text(head)
    with pytest.raises(ScenarioError, match="controller: Field required"):
        load_scenario(p)


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ScenarioError, match="unknown scenario 'moon'.*urban"):
        load_scenario("moon")
    with pytest.raises(ScenarioError, match="no such scenario file"):
        load_scenario("/nonexistent/x.toml")
