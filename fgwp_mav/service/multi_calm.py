"""Calm flight with several FGWs (``[planner] move_rule = "calm"``, ``[fleet] gateway = [1, 8]``).
Pure functions (no I/O).

The one-FGW rule (:func:`~fgwp_mav.service.calm.calm_plan`) per set of FGWs. The options are
"every FGW stays", "only the FGWs of a subset move" and "every FGW moves" (the plan's K-center):

* **Stay**: every FAP, served by its nearest FGW where the FGWs were sent, with its required SNR
  plus ``stay_margin_db``. When that power is at most the plan's, the FGWs stay at the plan's
  power ("their positions still serve the plan").
* **A subset moves**: the FGWs outside it stay, the others go where they serve best with those
  fixed (the exact K-center with fixed FGWs, :func:`~fgwp_mav.placement.fixed.k_center_fixed`;
  the FAPs left to the staying FGWs keep the stay margin).
* **Every FGW moves**: the plan itself.

The option with the **fewest moving FGWs** whose power is less than ``power_threshold_db`` above
the plan's is flown (ties: the lower power, then the shorter flight): a move (of one more FGW)
happens only when it saves at least the threshold. An FGW whose position is no longer a valid
setpoint (a FAP came within the separation, or the venue changed) always moves. The MCS
hysteresis (:func:`calm.hold_mcs`) is applied by the planner whatever the number of FGWs. The
rule does not apply while any FGW is latched by an operator override (the power then follows the
pilot, :mod:`multi_fgw`), nor before every FGW has been sent somewhere.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, cast

import numpy as np
from numpy.typing import NDArray

from ..placement.fixed import fixed_levels_s, k_center_fixed
from ..radio import dispatch_power_dbm
from .config import ServiceConfig
from .multi_fgw import MOVE_EPS_M, radius_per_s_m
from .safety import setpoint_violation

if TYPE_CHECKING:
    from .planner import Plan

Vec3 = tuple[float, float, float]
FIXED_TIME_BUDGET_S = 0.5  # per K-center with fixed FGWs (only with 2 or more free FGWs)


@dataclass(frozen=True)
class CalmOption:
    """One option of the rule: ``moving`` the indices (in ``cfg.fleet.gateways`` order) of the FGWs
    that move, ``positions_m`` every FGW's position after it, ``power_dbm`` the dispatched power
    there (None: not possible: above p_max or no valid position), ``flight_m`` the total flight."""

    moving: tuple[int, ...]
    positions_m: tuple[Vec3, ...]
    power_dbm: float | None
    flight_m: float


def _to_power(cfg: ServiceConfig, level_s: float) -> float | None:
    r = cfg.radio
    if not level_s > 0 or not math.isfinite(level_s):
        return None if not math.isfinite(level_s) else r.p_min_dbm
    raw = 20.0 * math.log10(level_s)
    if raw > r.p_max_dbm + 1e-9:
        return None
    return dispatch_power_dbm(raw, r.tx_power_step_db, r.p_min_dbm, r.p_max_dbm)


def match_plan_targets(current_m: Sequence[Vec3], targets_m: Sequence[Vec3]) -> list[Vec3]:
    """The plan's targets (an arbitrary order) re-ordered to the FGWs: the assignment with the
    shortest total flight from ``current_m`` (every permutation; K is small)."""
    best, best_d = list(targets_m), math.inf
    perms = itertools.permutations(targets_m) if len(targets_m) <= 6 else [tuple(targets_m)]
    for perm in perms:
        d = sum(math.dist(c, t) for c, t in zip(current_m, perm, strict=True))
        if d < best_d - 1e-12:
            best, best_d = list(perm), d
    return best


def calm_options(
    cfg: ServiceConfig,
    current_m: Sequence[Vec3],
    new_m: Sequence[Vec3],
    fap_m: NDArray[np.float64],
    required_snr_db: Sequence[float],
    plan_power_dbm: float,
    threshold_db: float | None = None,
) -> list[CalmOption]:
    """The options of the rule (see the module docstring) by number of moving FGWs: stay, each
    proper subset moving (to the K-center with the others fixed), then all. With
    ``threshold_db`` the larger subsets are not solved once a smaller one is acceptable to
    :func:`choose` (the answer is the same; staying is then one nearest-FGW evaluation)."""
    p = cfg.planner
    k = len(current_m)
    d = p.min_separation_m
    lo, hi = np.asarray(cfg.venue.min, float), np.asarray(cfg.venue.max, float)
    P = np.asarray(fap_m, float).reshape(-1, 3)
    a_plan = radius_per_s_m(cfg, required_snr_db)
    a_stay = radius_per_s_m(cfg, [x + p.stay_margin_db for x in required_snr_db])
    fap_list = [tuple(map(float, q)) for q in P]
    invalid = {
        g
        for g in range(k)
        if setpoint_violation(current_m[g], fap_list, cfg.venue.min, cfg.venue.max, d) is not None
    }
    for g, h in itertools.combinations(range(k), 2):  # two staying FGWs must keep d as well
        if math.dist(current_m[g], current_m[h]) < d * (1 - 1e-7):
            invalid |= {g, h}
    out: list[CalmOption] = []
    for n_move in range(k):
        for moving in itertools.combinations(range(k), n_move):
            if not invalid <= set(moving):
                continue
            fixed = [g for g in range(k) if g not in moving]
            F = np.array([current_m[g] for g in fixed], float)
            c = fixed_levels_s(P, a_stay, F)
            pos = [tuple(map(float, q)) for q in current_m]
            if moving:
                r = k_center_fixed(
                    P,
                    a_plan,
                    lo,
                    hi,
                    d,
                    F,
                    len(moving),
                    fixed_level_s=c,
                    time_budget_s=FIXED_TIME_BUDGET_S,
                )
                if r.positions_m is None:
                    continue  # moving them serves nobody better than staying
                for g, q in zip(moving, r.positions_m, strict=True):
                    pos[g] = tuple(map(float, q))
                level = float(np.minimum(c, _nearest_levels(r.positions_m, P, a_plan)).max())
            else:
                level = float(c.max()) if len(c) else 0.0
            flight = sum(math.dist(current_m[g], pos[g]) for g in moving)
            out.append(CalmOption(moving, tuple(pos), _to_power(cfg, level), flight))  # type: ignore[arg-type]
        if threshold_db is not None and any(
            _acceptable(o, plan_power_dbm, threshold_db) for o in out
        ):
            break
    full = tuple(range(k))
    out.append(
        CalmOption(
            full,
            tuple(tuple(map(float, q)) for q in new_m),  # type: ignore[misc]
            plan_power_dbm,
            sum(math.dist(c, t) for c, t in zip(current_m, new_m, strict=True)),
        )
    )
    return out


def _nearest_levels(
    X: NDArray[np.float64], P: NDArray[np.float64], a: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Each FAP's level from its nearest FGW of ``X``."""
    d = np.linalg.norm(P[:, None, :] - X[None, :, :], axis=2)
    return d.min(axis=1) / a


def _acceptable(o: CalmOption, plan_power_dbm: float, threshold_db: float) -> bool:
    thr = max(threshold_db, 1e-9)
    return o.power_dbm is not None and o.power_dbm - plan_power_dbm < thr - 1e-12


def choose(options: Sequence[CalmOption], plan_power_dbm: float, threshold_db: float) -> CalmOption:
    """The option with the fewest moving FGWs whose power is less than ``threshold_db`` above the
    plan's (ties: lower power, then shorter flight); the last option (every FGW moves) otherwise."""
    ok = [o for o in options if _acceptable(o, plan_power_dbm, threshold_db)]
    if not ok:
        return options[-1]
    return min(ok, key=lambda o: (len(o.moving), o.power_dbm, o.flight_m))


def calm_plan_multi(
    cfg: ServiceConfig,
    plan: Plan,
    current_targets_enu_m: dict[int, Vec3] | None,
    latched: Sequence[int] = (),
) -> tuple[Plan, str | None]:
    """The K-FGW plan to dispatch under the calm move rule, and why (some of) the FGWs stay (None:
    every FGW moves, or the rule does not apply; when every FGW moves the plan's notes say why).
    ``current_targets_enu_m``: where each FGW was last sent, by system id."""
    p, gws = cfg.planner, cfg.fleet.gateways
    if (
        p.move_rule != "calm"
        or len(gws) < 2
        or latched
        or not current_targets_enu_m
        or any(s not in current_targets_enu_m for s in gws)
        or plan.tx_power_dbm is None
        or plan.placement is None
        or plan.status != "optimal"
        or not plan.faps
        or len(plan.fgw_targets_enu_m) != len(gws)
    ):
        return plan, None
    current = [cast(Vec3, tuple(map(float, current_targets_enu_m[s]))) for s in gws]
    new = match_plan_targets(current, plan.fgw_targets_enu_m)  # type: ignore[arg-type]
    if all(math.dist(c, t) <= MOVE_EPS_M for c, t in zip(current, new, strict=True)):
        return plan, None
    by_id = {f.id: f for f in plan.placement.faps}
    snr = [by_id[f"fap{f.system_id}"].required_snr_db for f in plan.faps]
    fap_m = np.array([f.position_enu_m for f in plan.faps], float)
    options = calm_options(
        cfg,
        current,
        new,
        fap_m,
        snr,
        plan.tx_power_dbm,  # type: ignore[arg-type]
        p.power_threshold_db,
    )
    best = choose(options, plan.tx_power_dbm, p.power_threshold_db)
    if len(best.moving) == len(gws):  # the plan as it is, with the reason in its notes
        stay = next((o for o in options if not o.moving), None)
        if stay is None:
            because = "staying is not possible: an FGW's position is no longer a valid setpoint"
        elif stay.power_dbm is None:
            because = f"staying would need more than p_max {cfg.radio.p_max_dbm:g} dBm"
        else:
            because = (
                f"staying would need {stay.power_dbm:g} dBm, the plan {plan.tx_power_dbm:g} dBm"
            )
        return replace(plan, notes=[*plan.notes, f"calm flight: every FGW moves ({because})"]), None
    assert best.power_dbm is not None
    power = max(plan.tx_power_dbm, best.power_dbm)
    staying = [gws[g] for g in range(len(gws)) if g not in best.moving]
    moving = [gws[g] for g in best.moving]
    if not moving:
        if best.power_dbm <= plan.tx_power_dbm + 1e-9:
            why = "calm flight: the FGWs' positions still serve the plan"
        else:
            why = f"calm flight: moving would save only {best.power_dbm - plan.tx_power_dbm:g} dB"
    else:
        why = (
            f"calm flight: only FGW {', '.join(map(str, moving))} moves, FGW "
            f"{', '.join(map(str, staying))} stays (moving every FGW would save only "
            f"{best.power_dbm - plan.tx_power_dbm:g} dB more)"
        )
    from fleet.frames import EnuPoint, enu_to_geodetic

    from .planner import origin_of

    targets = [cast(Vec3, tuple(q)) for q in best.positions_m]
    geos = [enu_to_geodetic(EnuPoint(*q), origin_of(cfg)) for q in targets]
    return replace(
        plan,
        fgw_target_enu_m=targets[0],
        fgw_target_geo=geos[0],
        fgw_targets_enu_m=targets,
        fgw_targets_geo=geos,
        tx_power_dbm=power,
        notes=[*plan.notes, why],
    ), why


def would_dispatch_multi(
    cfg: ServiceConfig, plan: Plan, sent: dict[int, Vec3] | None, power_dbm: float | None
) -> bool:
    """Would the several-FGW dispatcher send ``plan``, given where it last sent each FGW and at
    what power (:meth:`MultiDispatch.reason_to_dispatch` without the vehicles' confirmations)?"""
    gws, p = cfg.fleet.gateways, cfg.planner
    if plan.tx_power_dbm is None or len(plan.fgw_targets_enu_m) != len(gws):
        return False
    if not sent or power_dbm is None or any(s not in sent for s in gws):
        return True
    if abs(plan.tx_power_dbm - power_dbm) >= max(p.power_threshold_db, 1e-9):
        return True
    return any(
        min(math.dist(t, q) for q in sent.values()) >= max(p.move_threshold_m, 1e-9)
        for t in plan.fgw_targets_enu_m
    )


def replay_dispatch_multi(cfg: ServiceConfig, plan: Plan, sent: dict) -> tuple[Plan, list[int]]:
    """One planning period of a replay with several FGWs (every FGW at its target at once): the
    calm rule from where each FGW was last sent (``sent["targets"]``, by system id), then the
    dispatch rule; ``sent`` is updated (``targets``, ``target`` the first FGW's, ``power``).
    Returns the plan and the system ids of the FGWs that moved."""
    gws = cfg.fleet.gateways
    targets: dict[int, Vec3] | None = sent.get("targets")
    plan, _ = calm_plan_multi(cfg, plan, targets)
    moved: list[int] = []
    if would_dispatch_multi(cfg, plan, targets, sent.get("power")):
        if targets and all(s in targets for s in gws):
            cur = [targets[s] for s in gws]
            new = match_plan_targets(cur, plan.fgw_targets_enu_m)  # type: ignore[arg-type]
            moved = [s for s, c, t in zip(gws, cur, new, strict=True) if math.dist(c, t) > 1e-3]
        else:
            new = list(plan.fgw_targets_enu_m)  # type: ignore[arg-type]
        sent["targets"] = dict(zip(gws, new, strict=True))
        sent["target"], sent["power"] = new[0], plan.tx_power_dbm
    return plan, moved


def replay_moves_multi(
    cfg: ServiceConfig,
    fap_positions: dict[int, Vec3],
    demands: Sequence[dict[int, float]],
) -> dict[str, object]:
    """:func:`calm.replay_moves` with several FGWs: how many FGW moves in all (``moves``), per
    FGW (``moves_per_fgw``), how far in all, and the mean dispatched power."""
    from fleet.modes import Flavour
    from fleet.registry import VehicleSnapshot

    from .planner import plan as make_plan

    sent: dict = {}
    last = None
    per = dict.fromkeys(cfg.fleet.gateways, 0)
    path_m, powers = 0.0, []
    for step in demands:
        snap = {
            s: VehicleSnapshot(
                s, Flavour.PX4, "AUTO.LOITER", True, True, pos, 0.1, None, None, step[s], 0.5, False
            )
            for s, pos in fap_positions.items()
        }
        p = make_plan(cfg, snap, last)
        last = p
        before = dict(sent.get("targets") or {})
        _, moved = replay_dispatch_multi(cfg, p, sent)
        for s in moved:
            per[s] += 1
            path_m += math.dist(before[s], sent["targets"][s])
        if sent.get("power") is not None:
            powers.append(sent["power"])
    return {
        "moves": sum(per.values()),
        "moves_per_fgw": per,
        "path_m": path_m,
        "mean_power_dbm": sum(powers) / max(len(powers), 1),
        "periods": len(demands),
    }
