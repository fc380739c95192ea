"""The options and checks that several commands share."""


import math
from typing import Annotated

import typer

from adaptive_mpc.errors import AdaptiveMPCError, ConfigError
from adaptive_mpc.output_files import check_output_file
from adaptive_mpc.scenario import load_scenario, scenario_names
from adaptive_mpc.schedule.mission import MissionSettings, mission_names
from adaptive_mpc.schedule.validate import ValidateSettings
from adaptive_mpc.sim.registry import has_world
from adaptive_mpc.sim.simulation import SimulationSettings
from adaptive_mpc.tuning.calibrate import CalibrationSettings
from adaptive_mpc.tuning.optimizers import DEFAULT as DEFAULT_OPTIMIZER
from adaptive_mpc.tuning.optimizers import OPTIMIZERS, PEERS

OPTIMIZER_HELP = (", ".join(f"{name} (the default: measured best on the urban loop at 100 and 300 evaluations)"
                             if name == DEFAULT_OPTIMIZER else name for name in OPTIMIZERS if name not in PEERS)
                  + f", or the peers {', '.join(PEERS)} (extra 'peers')")
SIM = SimulationSettings()
CAL = CalibrationSettings.asked()
RUN = MissionSettings()
VAL = ValidateSettings()

RerunOption = Annotated[str | None, typer.Option("--rerun", help="write a rerun recording to this .rrd file")]
RerunSpawnOption = Annotated[bool, typer.Option("--rerun-spawn", help="stream a rerun recording to a new viewer "
                                                                      "(needs a display)")]
PlotOption = Annotated[str | None, typer.Option("--plot", help="write a figure to this .png file")]
# the options of the commands that drive missions (run, validate)


def _scenario_help(names: list[str]) -> str:
    return f"scenario name ({', '.join(names) or 'none found'}) or path to a .toml file"


def _driven_scenarios() -> list[str]:
    """The scenarios known by name that have a world to drive (not the synthetic test problems)."""
    names = []
    for name in scenario_names():
        try:
            scenario, _ = load_scenario(name)
        except AdaptiveMPCError:  # a broken file: the command that is given it says what is wrong
            continue
        if has_world(scenario):
            names.append(name)
    return names


# each command's --scenario names what that command accepts
SCENARIO_HELP = _scenario_help(scenario_names())  # calibrate, benchmark: test problems too
DRIVEN_SCENARIO_HELP = _scenario_help(_driven_scenarios())  # simulate: a closed loop to drive
MISSION_NAMES = ", ".join(mission_names()) or "none found"
MissionOption = Annotated[str, typer.Option(help=f"mission name ({MISSION_NAMES}) or path to a .toml "
                                                 "file")]
TablesOption = Annotated[str | None, typer.Option(help="directory of the Pareto tables <kind>.json (default: the "
                                                       "shipped calibration/)")]
PolicyOption = Annotated[str | None, typer.Option(help="situation policy (default: scenarios/situations.toml)")]
AllowStaleOption = Annotated[bool, typer.Option("--allow-stale", help="schedule legs from tables made for another "
                                                "scenario or scenario version of their kind (warns)")]
PerturbOption = Annotated[str | None, typer.Option(
    "--perturb", help="drive the perturbed car: standard perturbations (heavy, light, wet, delay, noise, wind) "
                      "and .toml files of one's own, comma-separated (default: the nominal car)")]
LiveSelectionOption = Annotated[bool, typer.Option("--live-selection", help="select every situation's row live from "
                                                   "the table, also where the table has a refined schedule for "
                                                   "the policy's preferences")]


def check_outputs(rerun: str | None, rerun_spawn: bool, plot: str | None) -> None:
    """Refuse bad output options before any work is done."""
    from adaptive_mpc.viz.review import display_available

    if rerun is not None and rerun_spawn:
        raise ConfigError("give either --rerun PATH.rrd or --rerun-spawn, not both")
    if rerun is not None:
        check_output_file(rerun, "--rerun", ".rrd")
    if rerun_spawn and not display_available():
        raise ConfigError("--rerun-spawn needs a display; write a file with --rerun PATH.rrd and open it elsewhere")
    if plot is not None:
        check_output_file(plot, "--plot", ".png")


def time_model_value(text: str) -> str | float:
    """--time-model measured|paper|S -> the CalibrationSettings value."""
    if text in ("measured", "paper"):
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise ConfigError(f"--time-model must be measured, paper or a number of seconds > 0, got {text!r}")
    return value


TimeModelOption = Annotated[str, typer.Option(help="what an evaluation costs for the batch size and the overhead "
                                                   "in steps: measured (wall time), paper (20 s per 8.4e3 steps) "
                                                   "or S seconds")]
BATCH_RULE_HELP = ("adaptive variants' batch size: robust (against a full evaluation's time, at most doubling, "
                   "at most a quarter of the data) or paper (the paper's rule as written)")


def share_in_unit(value: float) -> float:
    if not (math.isfinite(value) and 0.0 < value <= 1.0):
        raise typer.BadParameter(f"must lie in (0, 1], got {value:g}")
    return value


def caught_messages(caught: list) -> list[str]:
    return list(dict.fromkeys(str(w.message) for w in caught))
