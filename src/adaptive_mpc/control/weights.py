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
#: the ``Weights`` fields each entry of theta sets to 10^theta_i, in theta's order (q_xy is q_x = q_y,
#: p_xy is p_x = p_y); q_psi and p_psi are fixed. ``theta_to_weights`` reads the mapping from here.
THETA_WEIGHTS = (("q_xy", "p_xy"), ("q_a", "p_a"), ("r_a",), ("r_omega",), ("r_v",))
Q_PSI = 1.0


class ThetaError(InputError):
    """A theta vector that is not a point of the box [-3, 4]^5."""


@dataclass(frozen=True)
class Weights:
    """The MPFC's cost weights: the diagonal entries of Q = diag(q_x, q_y, q_psi, q_a) (stage
    cost of the tracking errors and the lateral acceleration), P = diag(p_x, p_y, p_psi, p_a)
    (terminal cost) and R = diag(r_a, r_omega, r_v) (inputs); q_x = q_y = q_xy and
    p_x = p_y = p_xy.

    Build them from theta with ``theta_to_weights``; every weight is a positive number, without
    unit (the cost's terms are in SI units: m, rad, m/s, m/s^2, rad/s).

    Args:
        q_xy: weight of the position error [m] in x and y.
        q_psi: weight of the heading error [rad].
        q_a: weight of the lateral acceleration [m/s^2].
        r_a: weight of the target acceleration input [m/s^2].
        r_omega: weight of the steering-wheel rate input [rad/s].
        r_v: weight of the path speed's deviation from the desired speed [m/s].
        p_xy: terminal weight of the position error.
        p_psi: terminal weight of the heading error.
        p_a: terminal weight of the lateral acceleration.
    """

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
        """The weights in the MPFC's NLP parameter layout.

        Returns:
            (9,) q_xy, q_psi, q_a, r_a, r_omega, r_v, p_xy, p_psi, p_a.
        """
        return np.array(
            [self.q_xy, self.q_psi, self.q_a, self.r_a, self.r_omega, self.r_v, self.p_xy, self.p_psi, self.p_a]
        )

    @classmethod
    def from_vector(cls, v: np.ndarray) -> Weights:
        """The inverse of ``as_vector``.

        Args:
            v: (9,) weights in ``as_vector``'s order.

        Returns:
            The weights.

        Raises:
            TypeError: ``v`` has not 9 entries.
        """
        return cls(*(float(x) for x in v))

    def as_dict(self) -> dict[str, float]:
        """The weights by name.

        Returns:
            {name: weight} in ``as_vector``'s order (what ``on_weights`` receives).
        """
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
    if len(values) != THETA_DIM:
        raise ThetaError(f"{what} must be {THETA_DIM} comma-separated numbers t1,...,t{THETA_DIM}, got "
                         f"{len(values)} in {text!r}")
    try:
        return validate_theta(values)
    except ThetaError as exc:  # out of the box or not finite: say which option gave it
        raise ThetaError(f"{what} {text!r}: {exc}") from None


def unit_to_theta(x) -> np.ndarray:
    """The optimizers' unit box [0, 1]^5 -> theta in [-3, 4]^5 (theta = -3 + 7 x)."""
    return THETA_MIN + (THETA_MAX - THETA_MIN) * np.asarray(x, dtype=float)


def theta_to_unit(theta) -> np.ndarray:
    """Inverse of ``unit_to_theta``."""
    return (np.asarray(theta, dtype=float) - THETA_MIN) / (THETA_MAX - THETA_MIN)


def theta_to_weights(theta: Sequence[float] | np.ndarray, q_psi: float = Q_PSI) -> Weights:
    """The MPFC's weights of a theta, by the paper's N = 5 parametrization: q_xy = p_xy =
    10^theta1, q_a = p_a = 10^theta2, r_a = 10^theta3, r_omega = 10^theta4, r_v = 10^theta5,
    q_psi = p_psi fixed.

    Args:
        theta: (5,) exponents, each in [-3, 4] (log10 of the weights).
        q_psi: the fixed heading weight (stage and terminal).

    Returns:
        The weights.

    Raises:
        ThetaError: theta has not 5 entries, or one is not finite or outside [-3, 4] (the message
            names the entry).
    """
    t = 10.0 ** validate_theta(theta)
    return Weights(q_psi=q_psi, p_psi=q_psi, **{name: float(t[i]) for i, names in enumerate(THETA_WEIGHTS)
                                                for name in names})


def weights_to_theta(w: Weights) -> np.ndarray:
    """Inverse of theta_to_weights for weights that follow the N = 5 parametrization."""
    return np.log10([getattr(w, names[0]) for names in THETA_WEIGHTS])
