"""The operator's terminal view and the structured alarms behind every view."""

from __future__ import annotations

from fgwp_mav.service.alarms import Alarm, AlarmLog
from fgwp_mav.service.daemon import Daemon
from fgwp_mav.service.config import ServiceConfig


def test_alarm_log_keeps_states_events_and_a_bounded_history():
    log = AlarmLog(history=3)
    log.add(Alarm(1.0, "fgw_lost", "FGW lost", 1, True))
    log.add(Alarm(2.0, "planning", "planning failed", None, None))
    log.add(Alarm(3.0, "fap_lost", "FAP 3 lost", 3, True))
    assert [a.kind for a in log.active()] == ["fgw_lost", "fap_lost"]
    log.add(Alarm(4.0, "fgw_lost", "FGW back", 1, False))
    assert [a.kind for a in log.active()] == ["fap_lost"]
    assert len(log.history) == 3 and log.recent(1)[0].text == "FGW back"
    assert log.counts == {"fgw_lost": 2, "planning": 1, "fap_lost": 1}


def test_daemon_alarm_keeps_the_text_view_and_the_structured_one():
    d = Daemon(ServiceConfig.model_validate({"log": {"decision_log": None}}))
    d._alarm("something odd")  # the old call, as others' code makes it
    d._alarm("pilot took over", kind="operator_override", system_id=1, active=True)
    assert d.state.alarms[-1].endswith("pilot took over") and d.state.alarms[0].endswith("something odd")
    a = d.state.alarm_log.recent(1)[0]
    assert (a.kind, a.system_id, a.active) == ("operator_override", 1, True)
    assert d.state.alarm_log.recent(2)[0].kind == "other"
