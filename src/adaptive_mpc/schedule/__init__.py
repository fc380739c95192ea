"""Runtime scheduling of the MPFC's weights: Pareto tables, situations, preferences, the scheduler."""

from adaptive_mpc.schedule.decision import Decision
from adaptive_mpc.schedule.policy import load_policy
from adaptive_mpc.schedule.scheduler import Scheduler, SchedulerError
from adaptive_mpc.schedule.table import ParetoTable, load_table

__all__ = ["Decision", "ParetoTable", "Scheduler", "SchedulerError", "load_policy",
           "load_table"]
