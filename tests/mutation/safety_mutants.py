"""A mutation audit of the safety rules, run by hand (not collected by pytest: no ``test_`` name).

    python tests/mutation/safety_mutants.py              # every mutant, the table at the end
    python tests/mutation/safety_mutants.py S03 V05      # only these
    python tests/mutation/safety_mutants.py --check      # every mutant's text is still in its file

Each mutant is one textual change of one enforcing condition (a flipped comparison, a dropped
check, a skipped latch, a lowering before the arrival, a removed clamp, a tolerance widened ...).
For each, the script writes the mutated file in place, runs the test files that cover that rule
(``pytest -x -q``, fast unit tests first), restores the file byte for byte (also on Ctrl-C), and
records "killed" with the first failing test, or "survived". A mutant marked ``equivalent`` is a
change that cannot weaken the rule (a second, redundant guard behind another one); it is run and
reported all the same.

Bytecode: the mutated file's cached ``.pyc`` is removed before and after each run and the tests
run with ``PYTHONDONTWRITEBYTECODE``, so a stale ``.pyc`` can never hide (or keep) a mutant.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable

# the test files (or node ids) that cover each rule, fast unit tests first
SAFETY = ["tests/test_safety_units.py", "tests/test_safety.py", "tests/test_offboard_refused.py"]
SETPOINT = ["tests/test_safety_units.py", "tests/test_safety.py"]
FOLLOW = ["tests/test_safety_units.py", "tests/test_safety.py"]
DISPATCH = [
    "tests/test_dispatcher_safety.py",
    "tests/test_climb_hold.py",
    "tests/test_service.py::test_path_keeps_the_separation_or_detours_or_refuses",
    "tests/test_service.py::test_make_before_break_no_link_drops_during_a_transition",
    "tests/test_service.py::test_daemon_detours_around_a_fap_on_the_way",
    "tests/test_offboard_refused.py",
    "tests/test_safety.py",
]
PATH = [
    "tests/test_service.py::test_path_keeps_the_separation_or_detours_or_refuses",
    "tests/test_inside_separation.py",
    "tests/test_dispatcher_safety.py",
    "tests/test_service.py::test_daemon_detours_around_a_fap_on_the_way",
]
MULTI = [
    "tests/test_multi_fgw.py::test_transition_for_holds_the_worst_instant_one_fgw_at_a_time",
    "tests/test_climb_hold.py",
    "tests/test_multi_fgw_safety.py",
    "tests/test_multi_fgw_transition.py",
    "tests/test_multi_fgw.py",
]
MULTI_PATH = [
    "tests/test_multi_calm.py::test_a_fap_in_the_way_is_flown_round_with_the_power_of_the_legs",
    "tests/test_multi_calm.py::test_the_other_fgw_is_an_obstacle_during_each_phase",
    "tests/test_inside_separation.py",
    "tests/test_dispatcher_safety.py",
    "tests/test_multi_calm.py",
]
ONESHOT = [
    "tests/test_safety.py::test_dispatch_exits_with_its_own_code_when_the_pilot_takes_over",
    "tests/test_multi_dispatch.py",
]
FLEET = ["tests/test_safety_units.py", "tests/test_safety.py", "tests/test_fleet_link.py"]
CONFIG = ["tests/test_config.py", "tests/test_safety.py"]


@dataclass(frozen=True)
class Mutant:
    id: str
    rule: str  # pilot | mode | setpoint | power | doubt
    file: str
    old: str  # must occur exactly once in the file
    new: str
    what: str
    tests: tuple[str, ...]
    equivalent: str = ""  # why it cannot weaken the rule, when it cannot


def m(id_: str, rule: str, file: str, old: str, new: str, what: str, tests, eq: str = "") -> Mutant:
    return Mutant(id_, rule, file, old, new, what, tuple(tests), eq)


S = "fgwp_mav/service/safety.py"
D = "fgwp_mav/service/dispatcher.py"
P = "fgwp_mav/service/path.py"
MF = "fgwp_mav/service/multi_fgw.py"
MP = "fgwp_mav/service/multi_path.py"
DM = "fgwp_mav/service/daemon.py"
OS = "fgwp_mav/service/oneshot.py"
OF = "fleet/offboard.py"
MO = "fleet/modes.py"
C = "fgwp_mav/service/config.py"

MUTANTS: list[Mutant] = [
    # --- the pilot always wins; never undo a mode change the service did not make -------------
    m(
        "S01",
        "pilot",
        S,
        "    if prev.armed and not new.armed:",
        "    if False:",
        "a disarm is not an override",
        SAFETY,
    ),
    m(
        "S02",
        "pilot",
        S,
        "    if new.mode_class is ModeClass.RETURN_OR_LAND:\n",
        "    if False:\n",
        "RTL / LAND / BRAKE from the service's hold is not an override",
        SAFETY,
    ),
    m(
        "S03",
        "pilot",
        S,
        "if prev.mode_class is ModeClass.OFFBOARD and new.mode_class is not ModeClass.OFFBOARD:",
        "if False:",
        "leaving offboard control is not an override",
        SAFETY,
    ),
    m(
        "S04",
        "pilot",
        S,
        '        if commanded == "hold" and new.mode_class is ModeClass.HOLD:',
        "        if new.mode_class is ModeClass.HOLD:",
        "any hold after offboard is the service's (PX4's own failsafe loiter missed)",
        SAFETY,
    ),
    m(
        "S05",
        "pilot",
        S,
        "    if new.armed and new.mode_class is ModeClass.OTHER:",
        "    if False:",
        "a pilot's mode from hold is not an override",
        SAFETY,
    ),
    m(
        "S06",
        "pilot",
        S,
        "        if first_sight_counts and new.armed and new.mode_class in foreign:",
        "        if False:",
        "an armed FGW first seen in a pilot's mode is the service's",
        SAFETY,
    ),
    m(
        "S07",
        "pilot",
        S,
        "        if self.latched:\n            return False\n        self.commanded",
        "        self.commanded",
        "the latch does not refuse mode commands",
        SAFETY,
    ),
    m(
        "S08",
        "pilot",
        S,
        "            if obs.at_s - self.offboard_accepted_s < OFFBOARD_ACK_GRACE_S:",
        "            if True:",
        "an accepted offboard command no heartbeat ever shows is never an override",
        SAFETY,
    ),
    m(
        "S09",
        "pilot",
        S,
        "        if self.latched and self.resume_seen_s is not None and at_s > self.resume_seen_s:",
        "        if self.latched and self.resume_seen_s is not None and at_s >="
        " self.resume_seen_s:",
        "hand-back on a position no newer than the offboard heartbeat",
        SAFETY,
    ),
    m(
        "S10",
        "pilot",
        S,
        '            if self.resume == "mode" and obs.mode_class is ModeClass.OFFBOARD and'
        " obs.armed:",
        "            if obs.mode_class is ModeClass.OFFBOARD and obs.armed:",
        'override_resume = "never" hands back anyway',
        SAFETY,
    ),
    m(
        "S11",
        "pilot",
        S,
        "        if self.safety.latch.offboard_pending:",
        "        if False:",
        "a second offboard command while an accepted one is unresolved",
        SAFETY,
    ),
    m(
        "S12",
        "pilot",
        S,
        '        if not self.safety.latch.command("offboard"):\n            return'
        ' self._refused("offboard")\n',
        '        self.safety.latch.commanded = "offboard"\n',
        "SafePort sends offboard while latched",
        SAFETY,
    ),
    m(
        "S13",
        "pilot",
        S,
        '        if not self.safety.latch.command("hold"):\n            return'
        ' self._refused("hold")\n',
        "",
        "SafePort sends hold while latched (the daemon's own check remains)",
        SAFETY,
        "the daemon and the multi shutdown check the latch before hold_fgw",
    ),
    m(
        "S14",
        "pilot",
        DM,
        '        if self.safety.latched:\n            log.warning("shutdown: operator',
        '        if False:\n            log.warning("shutdown: operator',
        "the daemon's shutdown ignores the latch (SafePort's own check remains)",
        SAFETY,
        "SafePort.hold_fgw refuses while latched",
    ),
    m(
        "S15",
        "pilot",
        S,
        "        elif s.flavour is not Flavour.PX4 and self.stop_stream is not None:",
        "        elif False:",
        "ArduPilot's setpoint stream goes on after an override",
        SAFETY,
    ),
    m(
        "S16",
        "pilot",
        S,
        "        if s.latched and s.flavour is Flavour.PX4:\n           "
        ' s.counters["hold_stream_updates"]',
        '        if False:\n            s.counters["hold_stream_updates"]',
        "PX4's latched stream keeps the planned target, not the FGW's position",
        SAFETY,
    ),
    m(
        "S17",
        "pilot",
        S,
        '        if s.latched:\n            s.counters["setpoint_suppressed"] += 1\n           '
        " return\n",
        "",
        "SafePort streams planned targets while latched",
        SAFETY,
    ),
    m(
        "O01",
        "pilot",
        OS,
        "                applying.cancel()",
        "                pass",
        "dispatch does not stop at once on an override",
        ONESHOT,
    ),
    m(
        "O02",
        "pilot",
        OS,
        "        if safety.latched:  # stop at once",
        "        if False:  # stop at once",
        "dispatch goes on to its hand-over after an override",
        ONESHOT,
    ),
    m(
        "M01",
        "pilot",
        MF,
        '    if safety.latched:\n        log.warning("shutdown: operator override of FGW %d',
        '    if False:\n        log.warning("shutdown: operator override of FGW %d',
        "the several-FGW shutdown ignores a latch (SafePort's own check remains)",
        MULTI,
        "SafePort.hold_fgw refuses while latched",
    ),
    m(
        "F01",
        "pilot",
        OF,
        "        if not fresh and ap is not None and check(",
        "        if ap is not None and check(",
        "the shutdown hold assumed from a cached heartbeat",
        FLEET,
    ),
    m(
        "F02",
        "pilot",
        OF,
        '            t0 if fresh else -float("inf"),',
        '            -float("inf"),',
        "the shutdown hold confirmed from a heartbeat older than the command",
        FLEET,
    ),
    m(
        "F03",
        "pilot",
        MO,
        "        return px4_main_sub(custom_mode) == (PX4_MAIN_AUTO, PX4_SUB_LOITER)",
        "        return px4_main_sub(custom_mode)[0] == PX4_MAIN_AUTO",
        "any PX4 AUTO mode (RTL, LAND) confirms the hold",
        FLEET,
    ),
    # --- no setpoint outside the venue or inside the separation --------------------------------
    m(
        "V01",
        "setpoint",
        S,
        " or x < lo - VENUE_TOLERANCE_M",
        "",
        "the venue's lower bounds unchecked",
        SETPOINT,
    ),
    m(
        "V02",
        "setpoint",
        S,
        " or x > hi + VENUE_TOLERANCE_M",
        "",
        "the venue's upper bounds unchecked",
        SETPOINT,
    ),
    m("V03", "setpoint", S, "not math.isfinite(x) or ", "", "a NaN setpoint passes", SETPOINT),
    m(
        "V04",
        "setpoint",
        S,
        "VENUE_TOLERANCE_M = 1e-6",
        "VENUE_TOLERANCE_M = 0.25",
        "the venue tolerance widened to 25 cm",
        SETPOINT,
    ),
    m(
        "V05",
        "setpoint",
        S,
        "SEPARATION_TOLERANCE_M = 1e-3",
        "SEPARATION_TOLERANCE_M = 0.1",
        "the separation tolerance widened to 10 cm",
        SETPOINT,
    ),
    m(
        "V06",
        "setpoint",
        S,
        "        if d < min_separation_m - SEPARATION_TOLERANCE_M:",
        "        if d < min_separation_m - SEPARATION_TOLERANCE_M and False:",
        "the separation unchecked",
        SETPOINT,
    ),
    m(
        "V07",
        "setpoint",
        S,
        "    for f in fap_positions_enu_m:",
        "    for f in fap_positions_enu_m[:1]:",
        "only the first FAP's separation checked",
        SETPOINT,
    ),
    m(
        "V08",
        "setpoint",
        S,
        '        if why is not None:\n            s.counters["setpoint_refused"]',
        '        if False:\n            s.counters["setpoint_refused"]',
        "SafePort sends a refused setpoint",
        SETPOINT,
    ),
    m(
        "V09",
        "setpoint",
        C,
        "    min_separation_m: float = Field(1.0, gt=0)",
        "    min_separation_m: float = Field(1.0)",
        "a zero or negative separation accepted (the rule switched off by configuration)",
        CONFIG,
    ),
    m(
        "P01",
        "setpoint",
        P,
        "        return not len(every) or bool(np.all(leg_clearance_m(a, w, every) >= first_tol))",
        "        return not len(every) or bool(np.any(leg_clearance_m(a, w, every) >= first_tol))",
        "the first leg (straight or to a waypoint) clear of one FAP only, not of every one",
        PATH,
    ),
    m(
        "P02",
        "setpoint",
        P,
        "        if first_leg_ok(w) and leg_from_clearance_m(w, b, every, clearance_m).min()"
        " >= tol:",
        "        if first_leg_ok(w):",
        "a detour's second leg unchecked",
        PATH,
    ),
    m(
        "P03",
        "setpoint",
        P,
        "        np.clip(centre + r * d_m * (np.cos(ang) * v1 + np.sin(ang) * v2), lo, hi)",
        "        centre + r * d_m * (np.cos(ang) * v1 + np.sin(ang) * v2)",
        "a detour's waypoint not clamped to the venue",
        PATH,
    ),
    m(
        "P04",
        "setpoint",
        P,
        "    return np.where(now >= d, d, now - NEAR_TOLERANCE_M)",
        "    return np.where(now >= 2 * d, d, -np.inf)",
        "FAPs within 2 d of the start ignored by the path",
        PATH,
    ),
    m(
        "P05",
        "setpoint",
        P,
        "    return np.where(now >= d, d, now - NEAR_TOLERANCE_M)",
        "    return np.where(now >= d, d, -np.inf)",
        "a FAP already inside the separation at the start dropped from the first leg's check "
        "(the leg may fly through it)",
        PATH,
    ),
    m(
        "D01",
        "setpoint",
        D,
        "        if path is None:\n            out.action = out.action.blocked()",
        "        if path is None:\n            path = [target]\n        if False:\n           "
        " out.action = out.action.blocked()",
        "a blocked path flown straight",
        DISPATCH,
    ),
    m(
        "MP1",
        "setpoint",
        MP,
        "            if len(others) and leg_clearance_m(here, w, others).min() < tol:",
        "            if False:",
        "a detour blind to the other FGWs",
        MULTI_PATH,
    ),
    m(
        "MP2",
        "setpoint",
        P,  # the waypoints of path.detour_waypoints, shared with one FGW
        "        np.clip(centre + r * d_m * (np.cos(ang) * v1 + np.sin(ang) * v2), lo, hi)",
        "        centre + r * d_m * (np.cos(ang) * v1 + np.sin(ang) * v2)",
        "a several-FGW detour's waypoint not clamped to the venue",
        MULTI_PATH,
    ),
    m(
        "M02",
        "setpoint",
        MF,
        "                bool(all(legs_ok[k] for k in order) and min_fgw >= tol),",
        "                bool(all(legs_ok[k] for k in order)),",
        "the FGW order blind to FGW-FGW separation",
        MULTI,
    ),
    m(
        "M03",
        "setpoint",
        MF,
        "        if not tr.separation_ok:\n            out.action = DispatchAction.BLOCKED",
        "        if False:\n            out.action = DispatchAction.BLOCKED",
        "a blocked several-FGW transition flown",
        MULTI + MULTI_PATH,
    ),
    # --- never lower a power before the FGW is where the lower power suffices -------------------
    m(
        "D02",
        "power",
        D,
        "        if down:\n            if out.arrived:",
        "        if down:\n            if True:",
        "the power lowered without the arrival",
        DISPATCH,
    ),
    m(
        "D03",
        "power",
        D,
        "    if pos is None or math.dist(pos, point) > tol_m:",
        "    if pos is None or math.dist(pos, point) > 100 * tol_m:",
        "arrival 100 x the tolerance away",
        DISPATCH,
    ),
    m(
        "D04",
        "power",
        D,
        "        up = [s for s in uavs if self.power_dbm.get(s, -math.inf) < hold - 1e-9]",
        "        up = []",
        "the power never raised before the move",
        DISPATCH,
    ),
    m(
        "D05",
        "power",
        D,
        "        hold = power if start is None else max(power, self._climb_hold_dbm(plan, start,"
        " target))",
        "        hold = power",
        "a climbing move held at the end powers only",
        DISPATCH,
    ),
    m(
        "D06",
        "power",
        D,
        "        low = [s for s in uavs if self.power_dbm.get(s, -math.inf) < p_max - 1e-9]",
        "        low = []",
        "a detour flown without p_max",
        DISPATCH,
    ),
    m(
        "D07",
        "power",
        D,
        "        refuse_if_cancelled()\n        out.lowered = await self.set_power(down, power)",
        "        out.lowered = await self.set_power(down, power)",
        "one FGW: a transition whose cancel an await lost lowers",
        ["tests/test_multi_fgw_safety.py", *DISPATCH],
    ),
    m(
        "M04",
        "power",
        MF,
        "        up = [s for s in uavs if d.power_dbm.get(s, -math.inf) < hold - 1e-9]",
        "        up = [s for s in uavs if d.power_dbm.get(s, -math.inf) < end_power - 1e-9]",
        "several FGWs raised to the end power only, not the transition's",
        MULTI,
    ),
    m(
        "M05",
        "power",
        MF,
        "        late = await self._wait_all([s for s in self.gateways if s not in latched],"
        " ends)  # type: ignore[arg-type]",
        "        late = []",
        "several FGWs lowered without the final check that all are there",
        MULTI,
        "the flight loop already waits for each moving FGW's arrival, one after the other",
    ),
    m(
        "M06",
        "power",
        MF,
        "                late = await self._wait_all([s], {s: w}, settle=way)"
        "  # type: ignore[dict-item]",
        "                late = []",
        "the next FGW flies before the one before it arrived",
        MULTI,
    ),
    m(
        "M07",
        "power",
        MF,
        "            level = max(level + float(slack.max()) / float(a.min()), final) if len(a)"
        " else level",
        "            level = max(level, final) if len(a) else level",
        "a latched FGW's look-ahead left out of the transition's hold",
        MULTI,
    ),
    m(
        "M08",
        "power",
        MF,
        "                refuse_if_cancelled()  # a cancel swallowed on the way never lowers\n",
        "",
        "several FGWs: a transition whose cancel an await lost lowers",
        MULTI,
    ),
    m(
        "M09",
        "power",
        DM,
        "        while not t.done():\n            t.cancel()\n"
        "            await asyncio.wait({t}, timeout=CANCEL_AGAIN_S)\n",
        "        t.cancel()\n        await asyncio.wait({t})\n",
        "the planner waits to its end for a transition that lost its cancel (nothing re-planned)",
        ["tests/test_multi_fgw_safety.py"],
    ),
    # --- when in doubt hold and raise the power (and say why) -----------------------------------
    m(
        "L01",
        "doubt",
        S,
        "    if fgw_position_enu_m is None or not faps:\n        return r.p_max_dbm",
        "    if fgw_position_enu_m is None or not faps:\n        return r.p_min_dbm",
        "no FGW position: p_min instead of p_max",
        FOLLOW,
    ),
    m(
        "L02",
        "doubt",
        S,
        "    if any(not math.isfinite(float(x)) for x in req):\n        return r.p_max_dbm",
        "    if any(not math.isfinite(float(x)) for x in req):\n        return r.p_min_dbm",
        "a demand over capacity: p_min instead of p_max",
        FOLLOW,
    ),
    m(
        "L03",
        "power",
        S,
        "    dist = [math.dist(fgw_position_enu_m, p) + lookahead_m for p, _ in faps]",
        "    dist = [math.dist(fgw_position_enu_m, p) for p, _ in faps]",
        "the follow power without the look-ahead sphere",
        FOLLOW,
    ),
    m(
        "L04",
        "power",
        S,
        "    return max(fgw_speed_m_s, 0.0) * period_s + FOLLOW_MARGIN_M",
        "    return FOLLOW_MARGIN_M",
        "the look-ahead blind to the FGW's speed",
        FOLLOW,
    ),
    m(
        "L05",
        "power",
        S,
        "    return dispatch_power_dbm(float(max(need)), r.tx_power_step_db",
        "    return dispatch_power_dbm(float(min(need)), r.tx_power_step_db",
        "the follow power for the nearest FAP only",
        FOLLOW,
    ),
    m(
        "L06",
        "power",
        DM,
        "            if down and not up:  # never below",
        "            if down or up:  # never below",
        "(latched) lowering in the same plan as raising",
        FOLLOW,
        "both go to the same follow power, which covers the position and the look-ahead",
    ),
    m(
        "L07",
        "power",
        DM,
        "        power = follow_power_dbm(pos, faps, cfg, look)",
        "        power = follow_power_dbm(pos, faps, cfg, 0.0)",
        "(latched) the daemon follows without the look-ahead",
        FOLLOW,
    ),
    m(
        "L08",
        "power",
        DM,
        "        if self.safety.latched and last is not None and math.dist(m.enu_m, last) >="
        " FOLLOW_WAKE_M:",
        "        if self.safety.latched and last is not None and math.dist(m.enu_m, last) >= 100"
        " * FOLLOW_WAKE_M:",
        "(latched) no plan at once when the FGW has moved",
        FOLLOW,
    ),
    m(
        "L09",
        "doubt",
        D,
        "            if still:\n                out.power_results.update(await"
        " self.set_power(still, self.cfg.radio.p_max_dbm))",
        "            if False:\n                out.power_results.update(await"
        " self.set_power(still, self.cfg.radio.p_max_dbm))",
        "a UAV whose power is unknown not sent to p_max first",
        DISPATCH,
    ),
    m(
        "L10",
        "doubt",
        S,
        '            log.error("setpoint refused (%d so far): %s",'
        ' s.counters["setpoint_refused"], why)\n',
        "",
        "a refused setpoint not logged with its reason",
        SETPOINT,
    ),
    m(
        "W01",
        "separation",
        D,
        "    speed = port.fgw_speed_m_s()\n"
        "    return speed is not None and speed <= settle_speed_m_s",
        "    return True",
        "the next leg sent at a waypoint while the FGW is still fast (it carries on past it)",
        ["tests/test_waypoint_settle.py"],
    ),
    m(
        "W02",
        "separation",
        MF,
        "                way = i < len(legs) - 1  # at a waypoint it settles before it turns",
        "                way = False",
        "several FGWs: the next leg sent at a waypoint while the FGW is still fast",
        ["tests/test_waypoint_settle.py"],
    ),
    m(
        "W03",
        "separation",
        D,
        "        if not await self.wait_arrival("
        "way, self.cfg.dispatch.arrival_timeout_s, settle=True):",
        "        if not await self.wait_arrival(way, self.cfg.dispatch.arrival_timeout_s):",
        "one FGW: the target sent at the detour's waypoint while the FGW is still fast",
        ["tests/test_waypoint_settle.py"],
    ),
]


def _forget_bytecode(path: Path) -> None:
    """Remove the cached bytecode of ``path`` (a mutant of the same size and second could
    otherwise run the original's)."""
    for pyc in (path.parent / "__pycache__").glob(f"{path.stem}.*.pyc"):
        pyc.unlink(missing_ok=True)


def run_mutant(
    mu: Mutant, timeout_s: float, tests_over: list[str] | None = None
) -> tuple[str, str, float]:
    """Apply ``mu``, run its tests (or ``tests_over``), restore the file: (status, by which
    test, seconds)."""
    path = ROOT / mu.file
    original = path.read_text()
    if original.count(mu.old) != 1:
        return "stale", f"its text occurs {original.count(mu.old)} times in {mu.file}", 0.0
    tests = [t for t in (tests_over or mu.tests) if (ROOT / t.split("::")[0]).exists()]
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONDONTWRITEBYTECODE="1")
    t0 = time.monotonic()
    path.write_text(original.replace(mu.old, mu.new))
    _forget_bytecode(path)
    try:
        r = subprocess.run(
            [PY, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        out, code = r.stdout + r.stderr, r.returncode
    except subprocess.TimeoutExpired:
        out, code = "", -1
    finally:
        path.write_text(original)
        _forget_bytecode(path)
    took = time.monotonic() - t0
    if code == 0:
        return "survived", "", took
    if code == -1:
        return "killed", f"timeout after {timeout_s:g} s", took
    hit = re.search(r"^(FAILED|ERROR) (\S+)", out, re.M)
    if hit:
        return "killed", hit.group(2), took
    if code == 5:
        return "error", "no tests collected", took
    return "killed", f"pytest exit {code}: " + " ".join(out.strip().splitlines()[-1:]), took


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("ids", nargs="*", help="only these mutants (default: all)")
    ap.add_argument("--check", action="store_true", help="only check every mutant still applies")
    ap.add_argument("--timeout", type=float, default=600.0, help="per mutant, seconds")
    ap.add_argument(
        "--tests", nargs="+", help="run these test files instead of each mutant's own (a new test)"
    )
    args = ap.parse_args(argv)
    chosen = [mu for mu in MUTANTS if not args.ids or mu.id in args.ids]
    if args.check:
        bad = [
            (mu.id, n) for mu in chosen if (n := (ROOT / mu.file).read_text().count(mu.old)) != 1
        ]
        for id_, n in bad:
            print(f"{id_}: its text occurs {n} times")
        print(f"{len(chosen) - len(bad)} of {len(chosen)} mutants apply")
        return 1 if bad else 0
    # restore on SIGTERM too (KeyboardInterrupt unwinds through run_mutant's finally)
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    rows = []
    t_all = time.monotonic()
    for mu in chosen:
        status, by, took = run_mutant(mu, args.timeout, args.tests)
        rows.append((mu, status, by, took))
        print(f"{mu.id} {status:9s} {took:6.1f} s  {mu.what}  {by}", file=sys.stderr, flush=True)
    print("| mutant | rule | file | change | result | killed by | s |")
    print("|---|---|---|---|---|---|---:|")
    for mu, status, by, took in rows:
        note = f" (equivalent: {mu.equivalent})" if mu.equivalent and status == "survived" else ""
        print(
            f"| {mu.id} | {mu.rule} | `{mu.file}` | {mu.what} | {status}{note} | "
            f"{by.replace('tests/', '') or '-'} | {took:.0f} |"
        )
    n = {s: sum(1 for r in rows if r[1] == s) for s in ("killed", "survived", "stale", "error")}
    print(
        f"\n{len(rows)} mutants: {n['killed']} killed, {n['survived']} survived"
        + (f", {n['stale']} stale" if n["stale"] else "")
        + (f", {n['error']} errors" if n["error"] else "")
        + f" ({time.monotonic() - t_all:.0f} s)"
    )
    return 0 if not (n["stale"] or n["error"]) else 1


if __name__ == "__main__":
    sys.exit(main())
