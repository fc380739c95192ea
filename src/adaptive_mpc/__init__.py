"""adaptive-mpc: tune and schedule the cost weights of a path-following MPC for automated vehicles."""

__version__ = "0.1.0"
