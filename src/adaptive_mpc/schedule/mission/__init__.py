"""Missions: legs of different scenarios run back to back by one scheduler on one time line.

Three modules by role: ``spec`` (the mission file, its loaded legs, the legs held fixed),
``runner`` (driving the legs, their results, a run as a command asks for it) and ``score`` (the
mission, leg and situation scores). The names other modules use are importable from here.
"""

from adaptive_mpc.schedule.mission.runner import (
    LegResult,
    MissionResult,
    MissionRunner,
    MissionSettings,
    PreparedMission,
    Switch,
)
from adaptive_mpc.schedule.mission.score import (
    SCORE_SCALE,
    leg_score,
    mission_score,
    score_situations,
    situation_scores,
)
from adaptive_mpc.schedule.mission.spec import (
    DEFAULT_MISSION,
    MISSION_DIR,
    Leg,
    LegSpec,
    Mission,
    MissionError,
    MissionSpec,
    load_mission,
    mission_names,
    mission_path,
    parse_fixed,
    scenario_mission,
)

__all__ = ["DEFAULT_MISSION", "MISSION_DIR", "SCORE_SCALE", "Leg", "LegResult", "LegSpec", "Mission", "MissionError",
           "MissionResult", "MissionRunner", "MissionSettings", "MissionSpec", "PreparedMission", "Switch",
           "leg_score", "load_mission", "mission_names", "mission_path", "mission_score", "parse_fixed",
           "scenario_mission", "score_situations", "situation_scores"]
