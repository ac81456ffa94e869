"""Point-mass flight, vectorised over a whole fleet (pure functions, no I/O).

Each vehicle flies towards its setpoint with a bounded horizontal speed, climb rate and
acceleration, slowing down so that it stops on the setpoint (v = sqrt(2 a d)). Positions are venue
ENU metres; one call advances every vehicle by ``dt_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MotionLimits:
    max_speed_m_s: float = 8.0  # horizontal
    max_climb_m_s: float = 3.0  # vertical, up or down
    max_accel_m_s2: float = 4.0


def step(
    pos: NDArray[np.float64],
    vel: NDArray[np.float64],
    target: NDArray[np.float64],
    active: NDArray[np.bool_],
    dt_s: float,
    lim: MotionLimits,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Advance (N, 3) positions and velocities by ``dt_s`` towards (N, 3) targets.

    ``active`` False: the vehicle holds still (on the ground, crashed). Returns new arrays.
    """
    err = target - pos
    dist_h = np.hypot(err[:, 0], err[:, 1])
    dist_v = np.abs(err[:, 2])
    a = lim.max_accel_m_s2
    # the speed that still stops on the target, capped by the limits
    v_h = np.minimum(lim.max_speed_m_s, np.sqrt(2.0 * a * dist_h))
    v_v = np.minimum(lim.max_climb_m_s, np.sqrt(2.0 * a * dist_v))
    with np.errstate(invalid="ignore", divide="ignore"):
        dir_h = np.where(dist_h[:, None] > 1e-9, err[:, :2] / dist_h[:, None], 0.0)
    want = np.empty_like(vel)
    want[:, :2] = dir_h * v_h[:, None]
    want[:, 2] = np.sign(err[:, 2]) * v_v
    dv = want - vel
    dv_n = np.linalg.norm(dv, axis=1)
    max_dv = a * dt_s
    scale = np.where(dv_n > max_dv, max_dv / np.maximum(dv_n, 1e-12), 1.0)
    new_vel = vel + dv * scale[:, None]
    new_pos = pos + 0.5 * (vel + new_vel) * dt_s
    # never overshoot: a vehicle within one step of its target lands on it
    close = np.linalg.norm(err, axis=1) <= np.linalg.norm(new_vel, axis=1) * dt_s + 1e-9
    new_pos = np.where(close[:, None], target, new_pos)
    new_vel = np.where(close[:, None], 0.0, new_vel)
    new_pos = np.where(active[:, None], new_pos, pos)
    new_vel = np.where(active[:, None], new_vel, 0.0)
    return new_pos, new_vel
