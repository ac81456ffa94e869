"""The parameter server of a simulated vehicle: the autopilot's parameters (the flavour's defaults
and the spec's overrides, encoded by the flavour's rule) and the onboard computer's TX power
(``WIFI_TXPWR``, C-cast, checked against the radio's range and snapped to its step).

PARAM_REQUEST_READ (by name or index), PARAM_REQUEST_LIST and PARAM_SET answered as PX4 and
ArduPilot answer: an unknown name gets no answer, a wrong type or a value out of range gets the
old value back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from fleet.params import Encoding, ParamType, decode_value, encode_value

from .endpoint import Endpoint
from .flavours import FlavourRules
from .state import VehicleState

AUTOPILOT = mavlink2.MAV_COMP_ID_AUTOPILOT1
ONBOARD = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
TXPWR = "WIFI_TXPWR"


@dataclass
class SimParam:
    value: float | int
    ptype: ParamType
    default: float | int
    low: float | None = None
    high: float | None = None
    step: float | None = None


class ParamServer:
    """One vehicle's parameters per component; the TX power also lives in the fleet's arrays."""

    def __init__(self, rules: FlavourRules, state: VehicleState, endpoint: Endpoint):
        self.rules = rules
        self.state = state
        self.spec = state.spec
        self.endpoint = endpoint
        self.params: dict[int, dict[str, SimParam]] = {}

    def reset(self) -> None:
        """Back to the defaults (at boot and after a reboot)."""
        self.params = self._default_params()
        self.state.fleet.txpwr[self.state.idx] = self.tx_power_dbm

    def _default_params(self) -> dict[int, dict[str, SimParam]]:
        ap = {name: SimParam(v, t, v) for name, (v, t) in self.rules.params.items()}
        for name, value in self.spec.params.items():
            if name not in ap:
                raise ValueError(
                    f"system {self.spec.system_id}: parameter {name!r} is not one the simulated "
                    f"{self.rules.flavour.value} vehicle has"
                )
            ap[name].value = int(value) if ap[name].ptype is not ParamType.REAL32 else float(value)
        lo, hi = self.spec.tx_power_range_dbm
        cc = {
            TXPWR: SimParam(
                float(self.spec.tx_power_dbm),
                ParamType.REAL32,
                float(self.spec.tx_power_dbm),
                lo,
                hi,
                self.spec.tx_power_step_db,
            )
        }
        return {AUTOPILOT: ap, ONBOARD: cc}

    @property
    def tx_power_dbm(self) -> float:
        return float(self.params[ONBOARD][TXPWR].value)

    def value(self, name: str, default: float) -> float:
        """An autopilot parameter's value (``default`` when the flavour has no such parameter)."""
        p = self.params[AUTOPILOT].get(name)
        return float(p.value) if p is not None else default

    # --- the protocol ---
    def handle(self, comp: int, m: Any) -> bool:
        """Serve one PARAM_* message for component ``comp``; True when it was one."""
        t = m.get_type()
        if t == "PARAM_SET":
            self._param_set(comp, m)
        elif t == "PARAM_REQUEST_READ":
            self._param_read(comp, m)
        elif t == "PARAM_REQUEST_LIST":
            for i, name in enumerate(self.params[comp]):
                self._param_value(comp, name, i)
        else:
            return False
        return True

    def _encoding(self, comp: int) -> Encoding:
        return self.rules.encoding if comp == AUTOPILOT else Encoding.CAST

    def _param_value(self, comp: int, name: str, index: int | None = None) -> None:
        p = self.params[comp][name]
        names = list(self.params[comp])
        raw = encode_value(p.value, p.ptype, self._encoding(comp))
        self.endpoint.emit(
            comp,
            self.endpoint.codecs[comp].param_value_encode(
                name.encode(),
                raw,
                int(p.ptype),
                len(names),
                names.index(name) if index is None else index,
            ),
        )

    def _param_read(self, comp: int, m: Any) -> None:
        names = list(self.params[comp])
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        if m.param_index >= 0:
            if m.param_index < len(names):
                self._param_value(comp, names[m.param_index], m.param_index)
            return
        if name in self.params[comp]:
            self._param_value(comp, name)

    def _param_set(self, comp: int, m: Any) -> None:
        name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
        p = self.params[comp].get(name)
        if p is None:
            self.state.count("param_unknown")
            return  # PX4 and ArduPilot stay silent for an unknown name
        if int(m.param_type) != int(p.ptype):
            self.state.count("param_wrong_type")
            self._param_value(comp, name)  # the old value: the write failed
            return
        value = decode_value(float(m.param_value), p.ptype, self._encoding(comp))
        if isinstance(value, float) and not math.isfinite(value):
            self.state.count("param_rejected")
        elif (p.low is not None and value < p.low - 1e-9) or (
            p.high is not None and value > p.high + 1e-9
        ):
            self.state.count("param_rejected")  # out of the radio's range: kept the old value
        else:
            if p.step:
                value = round(round(value / p.step) * p.step, 6)
            p.value = value
            if comp == ONBOARD and name == TXPWR:
                self.state.fleet.txpwr[self.state.idx] = value
            self.state.count("param_set")
        self._param_value(comp, name)
