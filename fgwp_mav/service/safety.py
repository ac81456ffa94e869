"""The operator-override safety core: the pilot always wins.

The dispatcher commands the FGW only through a :class:`SafePort`, which asks :class:`Safety`
first. :class:`Safety` knows what the service itself commanded (its own DO_SET_MODE, its hold at
shutdown, ``dispatch``'s hand-over) and watches the FGW's heartbeats. Any change of the FGW's mode
the service did not ask for is an **operator override** (:func:`classify_mode_change`):

* leaving offboard control (PX4 custom main mode != OFFBOARD, ArduPilot mode != GUIDED) for
  anything but the hold the service itself commanded;
* entering a landing, return or failsafe mode (PX4 AUTO.RTL, AUTO.LAND, AUTO.PRECLAND; ArduPilot
  RTL, LAND, SMART_RTL, AUTO_RTL, BRAKE) or a pilot's mode (POSCTL, ALT_HOLD, ...) while armed;
* a disarm;
* (the daemon, not ``dispatch``) an armed FGW first seen in such a mode: someone else flies it.

The override is **latched** (:class:`OverrideLatch`): from then on no mode command of any kind
goes to the FGW, not at shutdown either, and no position setpoint except, for PX4, a stream of
the FGW's *current* position (updated on every GLOBAL_POSITION_INT, so that a pilot who switches
back to Offboard gets a vehicle that holds where it is: PX4 refuses Offboard without a live
stream). ArduPilot gets no setpoint at all. The latch opens again only with
``[safety] override_resume = "mode"``, when the pilot (or another ground station) puts the FGW
back in OFFBOARD / GUIDED and a GLOBAL_POSITION_INT received *after* that heartbeat confirms
where it is; with ``"never"`` only a restart of the daemon clears it.

**The crossing race.** The service's own offboard command may land *after* the pilot's switch
(sent, latched meanwhile, then the autopilot takes it). The latch remembers that command until it
is resolved (a heartbeat shows it before any latch, it is refused, or its window is over: the
attempt's end + ``mode_timeout_s`` + :data:`OFFBOARD_ACK_GRACE_S`, or a late ACK + that grace).
An OFFBOARD/GUIDED heartbeat while latched and that command outstanding is the service's doing,
not a hand-back: the latch stays, the alarm says so ("crossed"), and that OFFBOARD never counts
as a hand-back until the FGW has been seen in another mode again.

A last-line rule holds whatever the planner says: no setpoint outside the venue box or within
``min_separation_m`` of a planned FAP (:func:`setpoint_violation`): refused, logged, counted.
The one exception is the latched PX4 stream of the FGW's current position (a hold where it
already is, not a move).

While latched the network follows the pilot (:func:`follow_power_dbm`): the common TX power is
what the FGW's actual position needs, with a look-ahead sphere (see there).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Literal

from pymavlink.dialects.v20 import common as mavlink2

from fleet.commands import CommandStatus
from fleet.frames import GeoPoint, geodetic_to_enu, plausible_geo
from fleet.listeners import notify
from fleet.modes import Flavour, decode_mode, flavour_of
from fleet.offboard import ModeResult, ModeStatus
from fleet.params import ParamResult

from ..radio import (
    MCS_TABLES,
    dispatch_power_dbm,
    k_db,
    required_snr_for_demand,
    required_tx_power_dbm,
)
from .config import ServiceConfig

log = logging.getLogger("fgwp_mav.safety")

Vec3 = tuple[float, float, float]

# the wake-up distance while latched: the planner runs again at once when the FGW has moved this far
FOLLOW_WAKE_M = 0.5
# the fixed part of the look-ahead radius (covers FOLLOW_WAKE_M plus the plan -> PARAM_SET round
# trip)
FOLLOW_MARGIN_M = 1.0
# an accepted offboard command whose mode no heartbeat shows this long after the ACK: the FGW is
# treated as having been in offboard (a pilot may have switched it away before its next heartbeat)
OFFBOARD_ACK_GRACE_S = 1.0
SEPARATION_TOLERANCE_M = 1e-3  # the solver places the FGW on the separation sphere, to rounding
VENUE_TOLERANCE_M = 1e-6


class ModeClass(StrEnum):
    OFFBOARD = "offboard"  # follows the service's setpoints (PX4 OFFBOARD, ArduPilot GUIDED)
    HOLD = "hold"  # the service's own hold (PX4 AUTO.LOITER, ArduPilot LOITER)
    TAKEOFF = "takeoff"  # PX4 AUTO.TAKEOFF
    RETURN_OR_LAND = "return_or_land"  # landing, return and failsafe modes
    OTHER = "other"  # a pilot's mode (POSCTL, ALT_HOLD, ...) or anything else


RETURN_OR_LAND_MODES = {
    Flavour.PX4: frozenset({"AUTO.RTL", "AUTO.LAND", "AUTO.PRECLAND"}),
    Flavour.ARDUPILOT: frozenset({"RTL", "LAND", "SMART_RTL", "AUTO_RTL", "BRAKE"}),
}


def classify_mode(flavour: Flavour, base_mode: int, custom_mode: int) -> tuple[str, ModeClass]:
    """The mode's name and what it means for the service."""
    name = decode_mode(flavour, base_mode, custom_mode)
    if flavour is Flavour.PX4:
        if name == "OFFBOARD":
            return name, ModeClass.OFFBOARD
        if name == "AUTO.LOITER":
            return name, ModeClass.HOLD
        if name == "AUTO.TAKEOFF":
            return name, ModeClass.TAKEOFF
    elif flavour is Flavour.ARDUPILOT:
        if name == "GUIDED":
            return name, ModeClass.OFFBOARD
        if name == "LOITER":
            return name, ModeClass.HOLD
    if name in RETURN_OR_LAND_MODES.get(flavour, frozenset()):
        return name, ModeClass.RETURN_OR_LAND
    return name, ModeClass.OTHER


@dataclass(frozen=True)
class ModeObservation:
    """One autopilot heartbeat of the FGW, as the safety core sees it."""

    mode: str
    mode_class: ModeClass
    armed: bool
    at_s: float


def observation(flavour: Flavour, base_mode: int, custom_mode: int, at_s: float) -> ModeObservation:
    name, cls = classify_mode(flavour, base_mode, custom_mode)
    return ModeObservation(name, cls, bool(base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED), at_s)


Commanded = Literal["offboard", "hold"] | None


def classify_mode_change(
    prev: ModeObservation | None,
    new: ModeObservation,
    commanded: Commanded,
    *,
    first_sight_counts: bool = True,
) -> str | None:
    """Is ``prev`` -> ``new`` an operator override? The reason, or None.

    ``commanded``: the last mode the service itself asked for. ``prev`` None: the first heartbeat
    heard (``first_sight_counts``: an armed FGW found in a pilot's or a return/land mode is someone
    else's)."""
    foreign = (ModeClass.OTHER, ModeClass.RETURN_OR_LAND)
    if prev is None:
        if first_sight_counts and new.armed and new.mode_class in foreign:
            return f"FGW found armed in {new.mode}: a pilot or another ground station flies it"
        return None
    if prev.armed and not new.armed:
        return f"FGW disarmed (in {new.mode})"
    if new.mode == prev.mode:
        return None
    if new.mode_class is ModeClass.RETURN_OR_LAND:
        return f"FGW switched to {new.mode} (landing, return or failsafe), not by the service"
    if prev.mode_class is ModeClass.OFFBOARD and new.mode_class is not ModeClass.OFFBOARD:
        if commanded == "hold" and new.mode_class is ModeClass.HOLD:
            return None
        return f"FGW left offboard control for {new.mode}, not by the service"
    if new.armed and new.mode_class is ModeClass.OTHER:
        return f"FGW switched to {new.mode}, not by the service"
    return None


@dataclass
class OverrideLatch:
    """What the service commanded, what the FGW did, and whether the pilot has it (pure state)."""

    resume: Literal["mode", "never"] = "mode"
    first_sight_counts: bool = True
    latched: bool = False
    reason: str = ""
    since_s: float | None = None
    times: int = 0  # overrides so far
    commanded: Commanded = None
    last: ModeObservation | None = None
    resume_seen_s: float | None = (
        None  # OFFBOARD/GUIDED seen while latched, waiting for a fresh position
    )
    offboard_accepted_s: float | None = (
        None  # the service's offboard command ACKed, no heartbeat shows it yet
    )
    # the crossing race: the service's last offboard command, sent and not yet resolved (shown by
    # a heartbeat before any latch, refused, or its window over). None: none outstanding; inf:
    # the attempt still runs; else the end of its window (see offboard_done)
    offboard_open_until_s: float | None = None
    offboard_timeout_s: float = 3.0  # the command's own timeout ([dispatch] mode_timeout_s)
    crossed: bool = False  # latched, and the FGW is in OFFBOARD/GUIDED because of that command
    crossed_from: str = ""  # the pilot's mode the late command undid
    crossings: int = 0  # the service's offboard command crossed the pilot's switch, so far

    def command(self, mode: Literal["offboard", "hold"]) -> bool:
        """The service is about to command ``mode``: False (and nothing may be sent) when
        latched."""
        if self.latched:
            return False
        self.commanded = mode
        if mode == "offboard":
            self.offboard_open_until_s = math.inf  # in flight until offboard_done
        return True

    def offboard_done(self, at_s: float, *, never_landing: bool = False) -> None:
        """The service's offboard attempt ended at ``at_s`` (returned, or cancelled by the latch).
        ``never_landing``: the command was refused (a NACK) or never sent, it cannot land. Else it
        may still be on its way (a copy in flight, a slow autopilot): its window stays open
        ``offboard_timeout_s`` + :data:`OFFBOARD_ACK_GRACE_S` longer (a heartbeat shows a mode
        change within that grace)."""
        if self.offboard_open_until_s is None:
            return
        if never_landing:
            self.offboard_open_until_s = None
        else:
            self.offboard_open_until_s = at_s + self.offboard_timeout_s + OFFBOARD_ACK_GRACE_S

    @property
    def offboard_in_flight(self) -> bool:
        """An offboard command of the service's, sent and not yet resolved: an OFFBOARD/GUIDED
        heartbeat after a latch, within its window, is that command landing late."""
        return self.offboard_open_until_s is not None

    def offboard_accepted(self, at_s: float) -> None:
        """The FGW ACKed the service's offboard command (COMMAND_ACK ACCEPTED)."""
        if self.offboard_open_until_s is not None:  # it lands now: a heartbeat shows it soon
            self.offboard_open_until_s = max(
                self.offboard_open_until_s, at_s + OFFBOARD_ACK_GRACE_S
            )
        already = (
            self.last is not None and self.last.mode_class is ModeClass.OFFBOARD
        )  # e.g. a duplicate ACK
        if (
            not self.latched
            and not already
            and self.commanded == "offboard"
            and self.offboard_accepted_s is None
        ):
            self.offboard_accepted_s = at_s

    @property
    def offboard_pending(self) -> bool:
        """An offboard command accepted whose mode no heartbeat has shown yet: no second one."""
        return self.offboard_accepted_s is not None

    def observe_mode(self, obs: ModeObservation) -> Literal["latched", "crossed"] | None:
        prev, self.last = self.last, obs
        if self.offboard_open_until_s is not None and obs.at_s > self.offboard_open_until_s:
            self.offboard_open_until_s = None  # its window is over: it will not land now
        if obs.mode_class is ModeClass.OFFBOARD:
            self.offboard_accepted_s = None
            if not self.latched:
                self.offboard_open_until_s = None  # shown: resolved
        elif self.offboard_accepted_s is not None and not self.latched:
            if obs.at_s - self.offboard_accepted_s < OFFBOARD_ACK_GRACE_S:
                return None  # may have been sent before the switch: wait for a later one
            # accepted, then never shown: it switched and someone switched it away (or it never
            # took the command): either way hands off
            prev = ModeObservation(
                "OFFBOARD (accepted)", ModeClass.OFFBOARD, obs.armed, self.offboard_accepted_s
            )
            self.offboard_accepted_s = None
        if self.latched:
            if obs.mode_class is ModeClass.OFFBOARD and self.offboard_in_flight:
                # the crossing race: our command landed after the pilot's switch; the FGW is in
                # OFFBOARD/GUIDED because of the service, which is not the pilot's hand-back
                self.resume_seen_s = None
                if self.crossed:
                    return None
                self.crossed, self.crossed_from = True, prev.mode if prev else "?"
                self.crossings += 1
                return "crossed"
            if obs.mode_class is not ModeClass.OFFBOARD:
                self.crossed = False  # the pilot switched again: a later OFFBOARD is theirs
            elif self.crossed:
                return None  # still the OFFBOARD the service caused, the window over or not
            if self.resume == "mode" and obs.mode_class is ModeClass.OFFBOARD and obs.armed:
                if self.resume_seen_s is None:
                    self.resume_seen_s = obs.at_s
            else:
                self.resume_seen_s = None
            return None
        why = classify_mode_change(
            prev, obs, self.commanded, first_sight_counts=self.first_sight_counts
        )
        if why is None:
            return None
        self.latched, self.reason, self.since_s, self.resume_seen_s = True, why, obs.at_s, None
        self.times += 1
        self.commanded = None
        return "latched"

    def observe_position(self, at_s: float) -> Literal["resumed"] | None:
        """A GLOBAL_POSITION_INT of the FGW at ``at_s``: the hand-back completes when it is newer
        than the heartbeat that showed OFFBOARD/GUIDED."""
        if self.latched and self.resume_seen_s is not None and at_s > self.resume_seen_s:
            self.latched, self.resume_seen_s = False, None
            self.crossed, self.offboard_open_until_s = False, None
            self.commanded = "offboard"  # the pilot chose it; leaving it again is an override
            return "resumed"
        return None

    @property
    def pilot_mode(self) -> str | None:
        return self.last.mode if self.latched and self.last else None


# --- pure rules -----------------------------------------------------------------------------------


def setpoint_violation(
    target_enu_m: Sequence[float],
    fap_positions_enu_m: Sequence[Sequence[float]],
    venue_min: Sequence[float],
    venue_max: Sequence[float],
    min_separation_m: float,
) -> str | None:
    """Why a setpoint must not be sent (outside the venue box, or within ``min_separation_m`` of a
    FAP), or None."""
    for x, lo, hi, ax in zip(target_enu_m, venue_min, venue_max, "xyz", strict=True):
        if not math.isfinite(x) or x < lo - VENUE_TOLERANCE_M or x > hi + VENUE_TOLERANCE_M:
            return f"setpoint {ax} = {x:.3f} m outside the venue [{lo:g}, {hi:g}]"
    for f in fap_positions_enu_m:
        d = math.dist(target_enu_m, f)
        if d < min_separation_m - SEPARATION_TOLERANCE_M:
            return (
                f"setpoint {d:.2f} m from a FAP at ({f[0]:.1f}, {f[1]:.1f}, {f[2]:.1f}), under "
                f"the {min_separation_m:g} m separation"
            )
    return None


def follow_lookahead_m(fgw_speed_m_s: float, period_s: float) -> float:
    """The look-ahead radius while the pilot flies: the distance the FGW covers in one planning
    period at its current speed, plus :data:`FOLLOW_MARGIN_M` (the planner also runs at once every
    :data:`FOLLOW_WAKE_M` of travel, so this margin covers the travel between two plans)."""
    return max(fgw_speed_m_s, 0.0) * period_s + FOLLOW_MARGIN_M


def follow_power_dbm(
    fgw_position_enu_m: Sequence[float] | None,
    faps: Sequence[tuple[Sequence[float], float]],
    cfg: ServiceConfig,
    lookahead_m: float,
) -> float:
    """The common TX power the FGW's *actual* position needs, with a look-ahead sphere: the worst
    case over every point within ``lookahead_m`` of the FGW, i.e. each FAP's required SNR at its
    distance plus ``lookahead_m`` (the farthest point of the sphere from that FAP). ``faps``:
    (position, demand in Mbit/s). Rounded up to the radio step, clamped to [p_min, p_max]; no
    position or a demand over capacity: p_max (when in doubt, raise)."""
    r = cfg.radio
    if fgw_position_enu_m is None or not faps:
        return r.p_max_dbm
    table = MCS_TABLES[r.mcs_table]
    demand_bps = [max(d * 1e6, 1.0) for _, d in faps]
    req, _ = required_snr_for_demand(demand_bps, len(faps), table)
    if any(not math.isfinite(float(x)) for x in req):
        return r.p_max_dbm
    dist = [math.dist(fgw_position_enu_m, p) + lookahead_m for p, _ in faps]
    need = required_tx_power_dbm(
        dist, [float(x) + r.snr_margin_db for x in req], k_db(r.frequency_hz, r.noise_dbm)
    )
    return dispatch_power_dbm(float(max(need)), r.tx_power_step_db, r.p_min_dbm, r.p_max_dbm)


# --- the watcher ---------------------------------------------------------------------------------


SafetyEvent = Callable[[str, "Safety"], None]  # ("latched" | "resumed", safety)


@dataclass
class FgwMotion:
    """The FGW's last reported position and speed (GLOBAL_POSITION_INT)."""

    geo: GeoPoint
    enu_m: Vec3
    speed_m_s: float
    at_s: float


class Safety:
    """Watches the FGW's heartbeats and positions on the link; holds the latch and the counters."""

    def __init__(
        self,
        cfg: ServiceConfig,
        *,
        first_sight_counts: bool = True,
        clock: Callable[[], float] = time.monotonic,
        gw: int | None = None,
    ):
        self.cfg = cfg
        self.gw = cfg.fleet.gateway_id if gw is None else gw  # several FGWs: one Safety each
        self.clock = clock
        self.latch = OverrideLatch(
            resume=cfg.safety.override_resume, first_sight_counts=first_sight_counts
        )
        self.latch.offboard_timeout_s = cfg.dispatch.mode_timeout_s
        self.counters: Counter = Counter()
        self.flavour: Flavour = Flavour.OTHER
        self.motion: FgwMotion | None = None
        self._listeners: list[SafetyEvent] = []
        self._position_listeners: list[Callable[[FgwMotion], None]] = []
        self._heard: asyncio.Event | None = None  # set on the FGW's next autopilot heartbeat

    @property
    def latched(self) -> bool:
        return self.latch.latched

    def on_event(self, fn: SafetyEvent) -> None:
        self._listeners.append(fn)

    def on_position(self, fn: Callable[[FgwMotion], None]) -> None:
        self._position_listeners.append(fn)

    def _emit(self, what: str) -> None:
        notify(self._listeners, (what, self), self.counters, log, "safety listener failed")

    def attach(self, link: Any) -> Callable[[], None]:
        return link.subscribe(self.on_message, ("HEARTBEAT", "GLOBAL_POSITION_INT", "COMMAND_ACK"))

    def on_message(self, m: Any, addr: Any, now: float) -> None:
        if m.get_srcSystem() != self.gw:
            return
        if m.get_type() == "COMMAND_ACK":
            if (
                m.command == mavlink2.MAV_CMD_DO_SET_MODE
                and m.result == mavlink2.MAV_RESULT_ACCEPTED
                and getattr(m, "target_system", 0) in (0, self.cfg.mavlink.system_id)
            ):
                self.latch.offboard_accepted(now)
            return
        if m.get_type() == "HEARTBEAT":
            if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or m.type == mavlink2.MAV_TYPE_GCS:
                return
            self.flavour = flavour_of(m.autopilot)
            self.observe_mode(observation(self.flavour, m.base_mode, m.custom_mode, now))
        else:
            self._position(m, now)

    async def wait_offboard_pending(self, timeout_s: float) -> bool | None:
        """Wait until the pending offboard command is resolved by a heartbeat: True (it shows
        offboard), False (latched), None (no answer within ``timeout_s``)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self.latch.offboard_pending and not self.latched:
            if self._heard is None:
                self._heard = asyncio.Event()
            try:
                async with asyncio.timeout(max(deadline - loop.time(), 0.0)):
                    await self._heard.wait()
            except TimeoutError:
                return None
        return not self.latched

    def observe_mode(self, obs: ModeObservation) -> None:
        try:
            self._observe_mode(obs)
        finally:
            if self._heard is not None:
                self._heard.set()
                self._heard = None

    def _observe_mode(self, obs: ModeObservation) -> None:
        what = self.latch.observe_mode(obs)
        if what == "crossed":
            self.counters["offboard_crossed"] += 1
            log.warning("%s", self.crossing_text())
            self._emit("crossed")
        if what == "latched":
            self.counters["override"] += 1
            log.info(
                "operator override latched: %s; from now on no mode command and %s",
                self.latch.reason,
                "only a stream of the FGW's own position"
                if self.flavour is Flavour.PX4
                else "no setpoint",
            )
            self._emit("latched")

    def _position(self, m: Any, now: float) -> None:
        lat, lon, alt = m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3
        if plausible_geo(lat, lon, alt) is not None:
            self.counters["position_dropped"] += 1
            return
        geo = GeoPoint(lat, lon, alt)
        o = self.cfg.venue.origin
        enu = geodetic_to_enu(geo, GeoPoint(o.lat, o.lon, o.alt)).as_tuple()
        speed = math.sqrt(m.vx**2 + m.vy**2 + m.vz**2) / 100.0
        self.motion = FgwMotion(geo, enu, speed, now)
        for fn in self._position_listeners:
            fn(self.motion)
        if self.latch.observe_position(now) == "resumed":
            log.info(
                "operator hand-back: FGW in %s, position confirmed: planning and dispatching again",
                self.latch.last.mode if self.latch.last else "?",
            )
            self.counters["resumed"] += 1
            self._emit("resumed")

    def crossing_text(self) -> str:
        """The alarm when the service's own offboard command landed after the pilot's switch."""
        mode = self.latch.last.mode if self.latch.last else "OFFBOARD"
        return (
            f"operator override on the FGW (system {self.gw}): our {mode} command crossed the "
            f"pilot's switch to {self.latch.crossed_from}: the FGW is in {mode} because of the "
            "service; it holds where it is; switch again to take it, or out and back to "
            f"{mode} to hand it back"
        )

    def alarm_text(self) -> str:
        then = (
            "the service resumes when the FGW is put back in OFFBOARD/GUIDED"
            if self.latch.resume == "mode"
            else 'override_resume = "never": restart the daemon to resume'
        )
        return f"operator override on the FGW (system {self.gw}): {self.latch.reason}; {then}"


def offboard_cannot_land(res: ModeResult) -> bool:
    """Is the offboard attempt ``res`` resolved for good: never sent (no stream, no vehicle) or
    refused by the autopilot (a NACK)? A timeout (no ACK) or MAVSDK's REJECTED (its own timeout
    among them) may still land."""
    if res.status in (ModeStatus.NO_STREAM, ModeStatus.NO_VEHICLE):
        return True
    c = res.command
    return (
        res.status is ModeStatus.REJECTED
        and c is not None
        and c.status
        in (
            CommandStatus.DENIED,
            CommandStatus.UNSUPPORTED,
            CommandStatus.FAILED,
            CommandStatus.CANCELLED,
            CommandStatus.TEMPORARILY_REJECTED,
            CommandStatus.REFUSED,
        )
    )


class SafePort:
    """A :class:`dispatcher.FleetPort` that asks :class:`Safety` before it commands the FGW."""

    def __init__(
        self,
        inner: Any,
        safety: Safety,
        fap_positions: Callable[[], list[Vec3]],
        stop_stream: Callable[[], None] | None = None,
    ):
        self.inner, self.safety, self.fap_positions = inner, safety, fap_positions
        self.stop_stream = stop_stream
        self.cfg = safety.cfg
        safety.on_event(self._on_event)
        safety.on_position(self._on_position)

    # FAP powers are always the service's business
    async def set_power(self, systems: list[int], power_dbm: float) -> dict[int, ParamResult]:
        return await self.inner.set_power(systems, power_dbm)

    async def read_power(self, systems: list[int]) -> dict[int, ParamResult]:
        return await self.inner.read_power(systems)

    def set_fgw_target(self, target: GeoPoint) -> None:
        s = self.safety
        if s.latched:
            s.counters["setpoint_suppressed"] += 1
            return
        o = self.cfg.venue.origin
        enu = geodetic_to_enu(target, GeoPoint(o.lat, o.lon, o.alt)).as_tuple()
        why = setpoint_violation(
            enu,
            self.fap_positions(),
            self.cfg.venue.min,
            self.cfg.venue.max,
            self.cfg.planner.min_separation_m,
        )
        if why is not None:
            s.counters["setpoint_refused"] += 1
            log.error("setpoint refused (%d so far): %s", s.counters["setpoint_refused"], why)
            return
        self.inner.set_fgw_target(target)

    def _refused(self, mode: str) -> ModeResult:
        self.safety.counters["mode_command_refused"] += 1
        return ModeResult(
            ModeStatus.REJECTED,
            self.safety.gw,
            mode,
            0.0,
            detail=f"not sent: operator override latched ({self.safety.latch.reason})",
        )

    async def start_offboard(self) -> ModeResult:
        if self.safety.latch.offboard_pending:  # one accepted command at a time: never a second one
            self.safety.counters["offboard_pending"] += 1
            ok = await self.safety.wait_offboard_pending(self.cfg.dispatch.mode_timeout_s)
            if ok:
                return ModeResult(
                    ModeStatus.CONFIRMED,
                    self.safety.gw,
                    "offboard",
                    0.0,
                    detail="the heartbeat shows the mode (the earlier, accepted command)",
                )
            if ok is False:
                return self._refused("offboard")
            return ModeResult(
                ModeStatus.NOT_CONFIRMED,
                self.safety.gw,
                "offboard",
                0.0,
                detail="not sent: the last offboard command was accepted, no heartbeat shows it",
            )
        if not self.safety.latch.command("offboard"):
            return self._refused("offboard")
        res: ModeResult | None = None
        try:
            res = await self.inner.start_offboard()
            return res
        finally:  # also when cancelled (the latch cancels the transition): it may still land
            self.safety.latch.offboard_done(
                self.safety.clock(), never_landing=res is not None and offboard_cannot_land(res)
            )

    async def hold_fgw(self) -> ModeResult:
        if not self.safety.latch.command("hold"):
            return self._refused("hold")
        return await self.inner.hold_fgw()

    def fgw_offboard(self) -> bool:
        return bool(self.inner.fgw_offboard())

    def fgw_position_enu(self) -> tuple[float, float, float] | None:
        return self.inner.fgw_position_enu()

    def fgw_speed_m_s(self) -> float | None:
        return self.inner.fgw_speed_m_s()

    def fgw_alive(self) -> bool:
        return bool(self.inner.fgw_alive())

    # --- while latched: PX4 holds where it is, ArduPilot gets nothing ---
    def _on_event(self, what: str, s: Safety) -> None:
        if what not in ("latched", "crossed"):  # crossed: in OFFBOARD it holds where it is
            return
        if s.flavour is Flavour.PX4 and s.motion is not None:
            self.inner.set_fgw_target(s.motion.geo)
        elif s.flavour is not Flavour.PX4 and self.stop_stream is not None:
            self.stop_stream()

    def _on_position(self, motion: FgwMotion) -> None:
        s = self.safety
        if s.latched and s.flavour is Flavour.PX4:
            s.counters["hold_stream_updates"] += 1
            self.inner.set_fgw_target(motion.geo)
