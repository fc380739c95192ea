"""theta <-> MPC cost weights: the paper's N = 5 exponent mapping (the only place that knows it).

q_x = q_y = p_x = p_y = 10^theta1,  q_a = p_a = 10^theta2,  r_a = 10^theta3,
r_omega = 10^theta4,  r_v = 10^theta5,  q_psi = p_psi fixed;  theta in [-3, 4]^5.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from adaptive_mpc.errors import InputError

THETA_DIM = 5
THETA_MIN = -3.0
THETA_MAX = 4.0
THETA_NAMES = ("theta1_q_xy", "theta2_q_a", "theta3_r_a", "theta4_r_omega", "theta5_r_v")
Q_PSI = 1.0


class ThetaError(InputError):
    """A theta vector that is not a point of the box [-3, 4]^5."""


@dataclass(frozen=True)
class Weights:
    """Diagonal entries of Q = diag(q_x, q_y, q_psi, q_a), P = diag(p_x, p_y, p_psi, p_a), R = diag(r_a, r_omega, r_v)."""

    q_xy: float
    q_psi: float
    q_a: float
    r_a: float
    r_omega: float
    r_v: float
    p_xy: float
    p_psi: float
    p_a: float

    def as_vector(self) -> np.ndarray:
        """The NLP parameter layout used by the MPFC."""
        return np.array(
            [self.q_xy, self.q_psi, self.q_a, self.r_a, self.r_omega, self.r_v, self.p_xy, self.p_psi, self.p_a]
        )

    @classmethod
    def from_vector(cls, v: np.ndarray) -> Weights:
        """Inverse of ``as_vector``."""
        return cls(*(float(x) for x in v))

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.__dict__.items()}


WEIGHT_VECTOR_SIZE = 9


def validate_theta(theta: Sequence[float] | np.ndarray) -> np.ndarray:
    """Return theta as a float array, or raise ThetaError naming what is wrong with it."""
    try:
        arr = np.asarray(theta, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ThetaError(f"theta must be {THETA_DIM} numbers: {exc}") from None
    if arr.shape != (THETA_DIM,):
        raise ThetaError(f"theta must have {THETA_DIM} entries, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argmax(bad))
        raise ThetaError(f"theta[{i}] ({THETA_NAMES[i]}) is {arr[i]}, not a finite number")
    out = (arr < THETA_MIN) | (arr > THETA_MAX)
    if out.any():
        i = int(np.argmax(out))
        raise ThetaError(f"theta[{i}] ({THETA_NAMES[i]}) = {arr[i]:g} lies outside [{THETA_MIN:g}, {THETA_MAX:g}]")
    return arr


def parse_theta(text: str, what: str = "theta") -> np.ndarray:
    """'t1,t2,t3,t4,t5' (as typed on a command line) -> validated theta."""
    parts = text.replace(" ", "").split(",")
    try:
        if "" in parts:
            raise ValueError
        values = [float(v) for v in parts]
    except ValueError:
        raise ThetaError(f"{what} must be {THETA_DIM} comma-separated numbers, got {text!r}") from None
    return validate_theta(values)


def unit_to_theta(x) -> np.ndarray:
    """The optimizers' unit box [0, 1]^5 -> theta in [-3, 4]^5 (theta = -3 + 7 x)."""
    return THETA_MIN + (THETA_MAX - THETA_MIN) * np.asarray(x, dtype=float)


def theta_to_unit(theta) -> np.ndarray:
    """Inverse of ``unit_to_theta``."""
    return (np.asarray(theta, dtype=float) - THETA_MIN) / (THETA_MAX - THETA_MIN)


def theta_to_weights(theta: Sequence[float] | np.ndarray, q_psi: float = Q_PSI) -> Weights:
    """Weights of the paper's N = 5 parametrization; theta is validated first."""
    t = 10.0 ** validate_theta(theta)
    return Weights(q_xy=t[0], q_psi=q_psi, q_a=t[1], r_a=t[2], r_omega=t[3], r_v=t[4], p_xy=t[0], p_psi=q_psi, p_a=t[1])


def weights_to_theta(w: Weights) -> np.ndarray:
    """Inverse of theta_to_weights for weights that follow the N = 5 parametrization."""
    return np.log10([w.q_xy, w.q_a, w.r_a, w.r_omega, w.r_v])
