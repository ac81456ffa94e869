"""Point-mass flight, vectorised over a whole fleet (pure functions, no I/O).

Each vehicle flies towards its setpoint with a bounded horizontal speed, climb rate and
acceleration, slowing down so that it stops on the setpoint (v = sqrt(2 a d)). The horizontal and
the vertical motion are limited apart, speed and acceleration (as PX4's MPC_XY_VEL_MAX /
MPC_ACC_HOR and MPC_Z_VEL_MAX_UP / MPC_ACC_UP_MAX): from rest, a move that climbs is curved, but
its horizontal and its vertical progress are each monotone and it never overshoots the setpoint
(one shared acceleration budget would let the climb's braking starve the horizontal braking: a
22.5 m move climbing 6.5 m overshot by 3 m). Positions are venue ENU metres; one call advances
every vehicle by ``dt_s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class MotionLimits:
    max_speed_m_s: float = 8.0  # horizontal
    max_climb_m_s: float = 3.0  # vertical, up or down
    max_accel_m_s2: float = 4.0  # horizontal, and vertical, each on its own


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
    max_dv = a * dt_s
    # the horizontal and the vertical change of velocity, each limited on its own
    dv_h = np.hypot(dv[:, 0], dv[:, 1])
    scale_h = np.where(dv_h > max_dv, max_dv / np.maximum(dv_h, 1e-12), 1.0)
    new_vel = vel.copy()
    new_vel[:, :2] += dv[:, :2] * scale_h[:, None]
    new_vel[:, 2] += np.clip(dv[:, 2], -max_dv, max_dv)
    new_pos = pos + 0.5 * (vel + new_vel) * dt_s
    # never overshoot: within one step of the target's horizontal position (or of its height), the
    # vehicle lands on it, each apart (the braking law lags the step; one axis still far must not
    # keep the other from stopping); the step itself reaching it counts too (it moves at the mean
    # of the two velocities)
    moved = new_pos - pos
    close_h = (dist_h <= np.hypot(new_vel[:, 0], new_vel[:, 1]) * dt_s + 1e-9) | (
        (moved[:, :2] * dir_h).sum(axis=1) >= dist_h - 1e-9
    )
    close_v = (dist_v <= np.abs(new_vel[:, 2]) * dt_s + 1e-9) | (
        moved[:, 2] * np.sign(err[:, 2]) >= dist_v - 1e-9
    )
    new_pos[:, :2] = np.where(close_h[:, None], target[:, :2], new_pos[:, :2])
    new_vel[:, :2] = np.where(close_h[:, None], 0.0, new_vel[:, :2])
    new_pos[:, 2] = np.where(close_v, target[:, 2], new_pos[:, 2])
    new_vel[:, 2] = np.where(close_v, 0.0, new_vel[:, 2])
    new_pos = np.where(active[:, None], new_pos, pos)
    new_vel = np.where(active[:, None], new_vel, 0.0)
    return new_pos, new_vel
