"""Perturbations as data: the standard ones and one's own file, their composition, their meaning
in the native plant and on highway-env's kinematic bicycle, the refusals, and the commands."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from adaptive_mpc.cli import app
from adaptive_mpc.scenario import load_scenario
from adaptive_mpc.sim.perturbation import NOMINAL, STANDARD, PerturbationError, compose, load_perturbation
from adaptive_mpc.sim.simulation import make_simulation
from adaptive_mpc.sim.worlds.hwenv import ControllerActuators
from adaptive_mpc.vehicle.params import BMW_320I
from adaptive_mpc.vehicle.plant import Plant, straight_driving_state

cli = CliRunner()


def test_names_files_and_their_composition(tmp_path):
    assert load_perturbation(None) is NOMINAL and NOMINAL.nominal
    assert set(STANDARD) == {"heavy", "light", "wet", "delay", "noise", "wind"}
    both = load_perturbation("heavy,delay,noise,noise")
    assert both.name == "heavy+delay+noise+noise" and both.mass_scale == pytest.approx(1.2)
    assert both.input_delay_s == pytest.approx(0.05)
    assert both.position_noise_m == pytest.approx(0.05 * np.sqrt(2))  # independent sources add in quadrature
    own = tmp_path / "mine.toml"
    own.write_text('name = "loaded"\nmass_scale = 1.3\ninput_delay_s = 0.08\n')
    assert load_perturbation(f"{own},wet").cornering_stiffness_scale == pytest.approx(0.7)
    for spec, fragment in (("wetx", "no perturbation 'wetx'"), ("wet,,delay", "empty name"),
                           (str(tmp_path / "none.toml"), "no such perturbation file")):
        with pytest.raises(PerturbationError, match=fragment):
            load_perturbation(spec)
    own.write_text('name = "x"\nfriction_scale = nan\n')
    with pytest.raises(PerturbationError, match="friction_scale"):
        load_perturbation(str(own))
    with pytest.raises(PerturbationError, match="allowed range"):
        compose([STANDARD["delay"]] * 11)  # 0.55 s of delay


def test_an_input_delay_holds_the_earlier_inputs_for_whole_plant_steps():
    x0 = straight_driving_state(0.0, 0.0, 0.0, 8.0)
    late, now = Plant(BMW_320I, 0.01, 10, x0, delay_steps=4), Plant(BMW_320I, 0.01, 4, x0)
    u1, u2 = np.array([1.0, 0.5]), np.array([-2.0, -0.3])
    xs1, _ = late.advance(u1)
    ref1, _ = now.advance(np.zeros(2))  # the first 4 steps: nothing commanded yet
    assert np.array_equal(xs1[:4], ref1)
    xs2, _ = late.advance(u2)
    rest = Plant(BMW_320I, 0.01, 1, xs1[3])
    # u1 reaches the plant 4 steps late and holds for 10 steps, then u2
    expect = [rest.advance(u1)[0][0] for _ in range(10)] + [rest.advance(u2)[0][0] for _ in range(6)]
    assert np.allclose(np.vstack([xs1[4:], xs2]), expect, rtol=0, atol=1e-12)


def _urban(perturbation=None):
    sim = make_simulation(load_scenario("urban")[0], perturbation=perturbation)
    return sim.evaluate(sim.default_theta)


def test_every_standard_perturbation_changes_the_urban_plant_and_not_the_controllers_model():
    nominal = _urban()
    assert _urban(NOMINAL).objectives == nominal.objectives
    for name, p in STANDARD.items():
        sim = make_simulation(load_scenario("urban")[0], perturbation=p)
        assert sim.mpfc.vehicle == BMW_320I  # the MPFC predicts with the nominal car
        r = sim.evaluate(sim.default_theta)
        assert r.feasible and r.objectives != nominal.objectives, name


def test_noise_is_seeded():
    a, b = _urban(STANDARD["noise"]), _urban(STANDARD["noise"])
    c = _urban(STANDARD["noise"].model_copy(update={"noise_seed": 7}))
    assert a.objectives == b.objectives != c.objectives


def test_the_kinematic_worlds_give_the_perturbations_their_meaning_or_refuse_them():
    act = ControllerActuators(BMW_320I, 0.1, compose([STANDARD["wet"], STANDARD["heavy"]]))
    assert act._perturbed(1.0, 0.1) == pytest.approx((1.0 / 1.2, 0.07))
    half = ControllerActuators(BMW_320I, 0.1, STANDARD["delay"])  # half a policy step late
    assert half._perturbed(2.0, 0.2) == pytest.approx((1.0, 0.1))  # half of the first command, half of none
    assert half._perturbed(3.0, 0.0) == pytest.approx((2.5, 0.1))  # the drive limit is 3 m/s²
    with pytest.raises(PerturbationError, match="lateral_force_n has no meaning in the highway world"):
        make_simulation(load_scenario("highway")[0], perturbation=STANDARD["wind"])
    sim = make_simulation(load_scenario("highway")[0], perturbation=STANDARD["heavy"])  # its inertia is ignored
    assert sim.world.perturbation.name == "heavy"


def test_the_commands_take_and_name_the_perturbation(tmp_path):
    res = cli.invoke(app, ["simulate", "--perturb", "wet", "--json", "--no-progress"])
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout)
    assert out["perturbation"] == "wet" and out["feasible"]
    for args, fragment in ((["simulate", "--perturb", "wind", "--scenario", "parking"], "no meaning in the parking"),
                           (["run", "--perturb", "wind", "--no-rerun"], "leg 'highway': perturbation 'wind'"),
                           (["simulate", "--perturb", "soaked"], "no perturbation 'soaked'")):
        res = cli.invoke(app, [*args, "--no-progress"])
        assert res.exit_code == 2 and fragment in res.output, res.output


def test_calibrate_on_a_perturbed_car_records_it_and_refuses_another_on_resume(tmp_path):
    from adaptive_mpc.schedule.table import load_table
    from adaptive_mpc.tuning.archive import inspect

    out = tmp_path / "u.json"
    base = ["calibrate", "--scenario", "urban", "--optimizer", "Rand", "--budget-evals", "2", "--batch-size", "2",
            "--backend", "serial", "--out", str(out), "--no-refine", "--no-progress", "--json"]
    res = cli.invoke(app, [*base, "--perturb", "wet"])
    assert res.exit_code == 0, res.output
    assert load_table(out).perturbation == STANDARD["wet"].model_dump()
    assert inspect(tmp_path / "u.sqlite")["perturbation"] == STANDARD["wet"].model_dump()
    res = cli.invoke(app, [*base, "--resume"])  # the nominal car against the wet run's archive
    assert res.exit_code == 2 and "perturbation" in res.output
    res = cli.invoke(app, [*base, "--resume", "--perturb", "wet", "--budget-evals", "3"])
    assert res.exit_code == 0, res.output
    for args, fragment in ((["--scenario", "dtlz2", "--perturb", "wet"], "no plant to perturb"),
                           (["--scenario", "highway", "--perturb", "wind"], "no meaning in the highway")):
        res = cli.invoke(app, ["calibrate", *args, "--budget-evals", "2", "--out", str(tmp_path / "x.json"),
                               "--no-progress"])
        assert res.exit_code == 2 and fragment in res.output, res.output
