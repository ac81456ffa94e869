"""Calm flight: the FGW moves only when the move buys something. Pure functions (no I/O).

* **Move rule** (:func:`calm_plan`, ``[planner] move_rule = "calm"``): the FGW stays where it was
  sent while that position still serves the plan, i.e. every planned FAP's SNR there, at the
  planned power, is at least its required SNR plus ``stay_margin_db``; then the plan is dispatched
  with the FGW's target left where it is (the power may still change). It moves when some FAP
  would fall short there, or when the move lowers the common power by at least
  ``power_threshold_db`` against what staying would need. ``"optimal"``: today's rule (always the
  max-margin point, subject to ``move_threshold_m``).
* **MCS hysteresis** (:func:`hold_mcs`): a FAP steps *down* an MCS only when its demand falls
  ``mcs_down_ratio`` below the threshold between the two MCSs (the fair-share rate of the lower
  one); steps up are immediate (they only ask for more SNR). The hold is off when the number of
  planned FAPs changes (the fair share changes with it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, cast

from ..radio import (
    MCS_TABLES,
    dispatch_power_dbm,
    k_db,
    required_snr_for_demand,
    required_tx_power_dbm,
)
from .config import ServiceConfig
from .safety import setpoint_violation

if TYPE_CHECKING:
    from .planner import Plan, PlannedFap

Vec3 = tuple[float, float, float]


def hold_mcs(
    cfg: ServiceConfig, faps: list[PlannedFap], previous: Plan | None
) -> tuple[list[PlannedFap], list[str]]:
    """The FAPs with the demand the MCS choice uses: a FAP that would step down an MCS while its
    demand is within ``mcs_down_ratio`` below the threshold keeps its previous (planned) demand."""
    ratio = cfg.planner.mcs_down_ratio
    if previous is None or ratio <= 0 or len(previous.faps) != len(faps):
        return faps, []
    table = MCS_TABLES[cfg.radio.mcs_table]
    n = len(faps)
    old = {f.system_id: f for f in previous.faps}
    out, notes = [], []
    for f in faps:
        o = old.get(f.system_id)
        if o is None:
            out.append(f)
            continue
        old_mbps = o.mcs_demand_mbps or o.demand_mbps
        row_new, row_old = (
            int(x)
            for x in table.required_row(
                [max(f.demand_mbps, 1e-6) * 1e6, max(old_mbps, 1e-6) * 1e6], n
            )
        )
        if row_new >= 0 and row_old > row_new:
            threshold_mbps = (
                table.phy_rate_bps[row_old - 1] / n / 1e6
            )  # above it, row_old is needed
            if f.demand_mbps >= threshold_mbps * (1.0 - ratio):
                out.append(replace(f, mcs_demand_mbps=o.mcs_demand_mbps or o.demand_mbps))
                notes.append(
                    f"FAP {f.system_id}: MCS held ({f.demand_mbps:.1f} Mbit/s is within "
                    f"{ratio:.0%} below the {threshold_mbps:.1f} Mbit/s threshold)"
                )
                continue
        out.append(f)
    return out, notes


def power_needed_dbm(
    cfg: ServiceConfig, position_enu_m: Sequence[float], faps: list[PlannedFap], margin_db: float
) -> float:
    """The common power (rounded up to the step, up to p_max) that serves every FAP from
    ``position_enu_m`` with ``margin_db`` over its required SNR; p_max + 1 when none does."""
    r = cfg.radio
    req, _ = required_snr_for_demand(
        [max((f.mcs_demand_mbps or f.demand_mbps) * 1e6, 1.0) for f in faps],
        len(faps),
        MCS_TABLES[r.mcs_table],
    )
    if any(not math.isfinite(float(x)) for x in req):
        return r.p_max_dbm + 1.0
    need = required_tx_power_dbm(
        [math.dist(position_enu_m, f.position_enu_m) for f in faps],
        [float(x) + r.snr_margin_db + margin_db for x in req],
        k_db(r.frequency_hz, r.noise_dbm),
    )
    raw = float(max(need))
    if raw > r.p_max_dbm + 1e-9:
        return r.p_max_dbm + 1.0
    return dispatch_power_dbm(raw, r.tx_power_step_db, r.p_min_dbm, r.p_max_dbm)


def calm_plan(
    cfg: ServiceConfig, plan: Plan, current_target_enu_m: Vec3 | None
) -> tuple[Plan, str | None]:
    """The plan to dispatch under the calm move rule, and why the FGW stays (None: it moves, or
    the rule does not apply)."""
    p = cfg.planner
    if (
        p.move_rule != "calm"
        or len(cfg.fleet.gateways) > 1  # several FGWs: multi_calm.calm_plan_multi
        or current_target_enu_m is None
        or plan.fgw_target_enu_m is None
        or plan.tx_power_dbm is None
        or plan.status != "optimal"
        or not plan.faps
    ):
        return plan, None
    if math.dist(current_target_enu_m, plan.fgw_target_enu_m) < 1e-9:
        return plan, None
    if (
        setpoint_violation(
            current_target_enu_m,
            [f.position_enu_m for f in plan.faps],
            cfg.venue.min,
            cfg.venue.max,
            p.min_separation_m,
        )
        is not None
    ):
        return plan, None  # a FAP came too close (or the venue changed): move
    stay = power_needed_dbm(cfg, current_target_enu_m, plan.faps, p.stay_margin_db)
    if stay > cfg.radio.p_max_dbm:
        return plan, None
    if stay <= plan.tx_power_dbm + 1e-9:
        why = "calm flight: the FGW's position still serves the plan"
        power = plan.tx_power_dbm
    elif stay - plan.tx_power_dbm < max(p.power_threshold_db, 1e-9):
        why = f"calm flight: moving would save only {stay - plan.tx_power_dbm:g} dB"
        power = stay
    else:
        return plan, None
    from fleet.frames import EnuPoint, enu_to_geodetic

    from .planner import origin_of

    geo = enu_to_geodetic(EnuPoint(*current_target_enu_m), origin_of(cfg))
    return replace(
        plan,
        fgw_target_enu_m=cast(Vec3, tuple(current_target_enu_m)),
        fgw_target_geo=geo,
        tx_power_dbm=power,
        notes=[*plan.notes, why],
    ), why


def replay_moves(
    cfg: ServiceConfig,
    fap_positions: dict[int, Vec3],
    demands: Sequence[dict[int, float]],
    fgw_start_enu_m: Vec3,
) -> dict[str, float]:
    """Replay a recorded demand trace (one ``{system: Mbit/s}`` per planning period) through the
    planner and the dispatch rule of ``cfg`` (the FGW at its target at once): how many times the
    FGW was moved, how far in all, and the mean dispatched power. With several FGWs
    (``cfg.fleet.gateways``): :func:`multi_calm.replay_moves_multi` (the FGW moves counted in all
    and per FGW; the first dispatch is not a move, so the start does not matter)."""
    if len(cfg.fleet.gateways) > 1:
        from .multi_calm import replay_moves_multi

        return replay_moves_multi(cfg, fap_positions, demands)  # type: ignore[return-value]
    from fleet.modes import Flavour
    from fleet.registry import VehicleSnapshot

    from .planner import plan as make_plan

    p_cfg = cfg.planner
    target: Vec3 | None = None
    power: float | None = None
    last = None
    moves, path_m = 0, 0.0
    powers: list[float] = []
    for step in demands:
        snap = {
            s: VehicleSnapshot(
                s, Flavour.PX4, "AUTO.LOITER", True, True, pos, 0.1, None, None, step[s], 0.5, False
            )
            for s, pos in fap_positions.items()
        }
        p = make_plan(cfg, snap, last)
        last = p
        p, _ = calm_plan(cfg, p, target)
        if p.fgw_target_enu_m is None or p.tx_power_dbm is None:
            continue
        new = p.fgw_target_enu_m
        dispatch = (
            power is None
            or abs(power - p.tx_power_dbm) >= max(p_cfg.power_threshold_db, 1e-9)
            or target is None
            or math.dist(target, new) >= max(p_cfg.move_threshold_m, 1e-9)
        )
        if dispatch:
            d = math.dist(target if target is not None else fgw_start_enu_m, new)
            if target is not None and d > 1e-3:
                moves += 1
                path_m += d
            target, power = new, p.tx_power_dbm
        assert power is not None  # no power yet is a dispatch, which sets it
        powers.append(power)
    return {
        "moves": moves,
        "path_m": path_m,
        "mean_power_dbm": sum(powers) / max(len(powers), 1),
        "periods": len(demands),
    }
