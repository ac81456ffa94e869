"""Structured alarms: what went wrong (or came right again), when, about which vehicle.

The daemon raises them with :meth:`Daemon._alarm`; the web page, the terminal view and the metrics
read them from :class:`AlarmLog`. An alarm with ``active`` True or False is a *state* (the FGW is
lost / is back, keyed by kind and system); ``active`` None is a one-off event (a planning failure).
"""

from __future__ import annotations

import time
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from typing import Any

ALARM_KINDS = (
    "fgw_lost",
    "fap_lost",
    "operator_override",
    "failsafe_audit",
    "duplicate_id",
    "battery",
    "infeasible",
    "decision_log",
    "address_conflict",
    "identity_conflict",
    "flavour_change",
    "link_down",
    "moved",
    "tlog",
    "planning",
    "dispatch",
    "offboard_refused",
    "other",
)


@dataclass(frozen=True)
class Alarm:
    """One alarm. ``t`` is wall-clock (unix) seconds."""

    t: float
    kind: str
    text: str
    system_id: int | None = None
    active: bool | None = None  # True raised, False cleared, None a one-off event

    def line(self) -> str:
        """The plain-text view: ``HH:MM:SS text`` (with ``cleared`` for a cleared state)."""
        return f"{time.strftime('%H:%M:%S', time.localtime(self.t))} {self.text}"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class AlarmLog:
    """A bounded history of alarms, the states still active, and a count per kind."""

    def __init__(self, history: int = 200):
        self.history: deque[Alarm] = deque(maxlen=history)
        self.counts: Counter[str] = Counter()
        self._states: dict[tuple[str, int | None], Alarm] = {}

    def add(self, alarm: Alarm) -> None:
        self.history.append(alarm)
        self.counts[alarm.kind] += 1
        if alarm.active is not None:
            self._states[(alarm.kind, alarm.system_id)] = alarm

    def active(self) -> list[Alarm]:
        """The states raised and not cleared since, oldest first."""
        return sorted((a for a in self._states.values() if a.active), key=lambda a: a.t)

    def recent(self, n: int = 20) -> list[Alarm]:
        """The last ``n`` alarms, newest last."""
        return list(self.history)[-n:]

    def lines(self, n: int = 5) -> list[str]:
        return [a.line() for a in self.recent(n)]

    def extend(self, alarms: Iterable[Alarm]) -> None:
        for a in alarms:
            self.add(a)
