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
        ('solver = "rti-gn-daqp"', 'solver = "snopt"', ["controller", "'snopt'"]),
        ('default_theta = [1.0, -1.0, 0.0, 0.0, 1.0]', 'default_theta = [1.0, -1.0, 0.0, 0.0, 9.0]',
         ["controller", "theta[4]", "outside [-3, 4]"]),
        ('e_lat_max_m = 1.5', 'e_lat_max = 1.5', ["crash.e_lat_max", "Extra inputs"]),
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


def _file_variant(tmp_path: Path, name: str, old: str, new: str) -> Path:
    text = resolve_scenario_path(name).read_text()
    assert old in text, f"fixture text {old!r} not in {name}.toml"
    p = tmp_path / f"{name}-variant.toml"
    p.write_text(text.replace(old, new, 1))
    return p


@pytest.mark.parametrize(
    "name, old, new, fragments",
    [
        ("urban", "ideal = [0.0, 0.0, 0.5]", "ideal = [nan, 0.0, 0.5]", ["calibration.ideal.0", "finite number"]),
        ("urban", "reference = [2.0, 0.6, 2.5]", "reference = [inf, 0.6, 2.5]",
         ["calibration.reference.0", "finite number"]),
        ("urban", "start = { x_m = 0.0,", "start = { x_m = nan,", ["road.start.x_m", "finite number"]),
        ("urban", "plant_dt_s = 0.01", "plant_dt_s = 0.1", []),  # allowed: one plant step per MPC step
        ("urban", "plant_dt_s = 0.01", "plant_dt_s = 1.0", ["simulation.plant_dt_s", "less than or equal to 0.1"]),
        ("urban", "plant_dt_s = 0.01", "plant_dt_s = 0.03", ["must divide controller.sample_time_s"]),
        ("urban", "lane_width_m = 3.5", "lane_width_m = true", ["road.lane_width_m", "valid number"]),
        ("urban", 'id = "urban"', 'id = "../../x"', ["id", "should match pattern"]),
        ("urban", "horizon_steps = 20", "horizon_steps = 20.0", ["controller.horizon_steps", "valid integer"]),
        ("dtlz2", "steps_per_evaluation = 8400", f"steps_per_evaluation = {2**63 - 1}",
         ["steps_per_evaluation", "less than or equal to"]),
        ("dtlz2", "eval_time_s = 0.0", "eval_time_s = inf", ["eval_time_s", "finite number"]),
        ("highway", "seed = 0", f"seed = {2**40}", ["highway.seed", "less than or equal to"]),
        ("highway", "traffic_speed_mps = [18.0, 28.0]", "traffic_speed_mps = [18.0, 28.0, 30.0]",
         ["highway.traffic_speed_mps", "at most 2 items"]),
    ],
)
def test_every_number_is_finite_typed_and_in_range(tmp_path, name, old, new, fragments):
    path = _file_variant(tmp_path, name, old, new)
    if not fragments:
        load_scenario(path)
        return
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    for frag in fragments:
        assert frag in msg, msg
