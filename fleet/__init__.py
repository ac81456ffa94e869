"""The MAVLink link to a whole fleet: one asyncio endpoint, the vehicle registry, and one module
per micro-service (params, commands, offboard), plus signing. See :class:`fleet.fleet.Fleet`.
"""

from .commands import CommandClient, CommandResult, CommandStatus
from .fleet import Fleet, FleetConfig
from .frames import EnuPoint, GeoPoint, enu_to_geodetic, geodetic_to_enu
from .link import Endpoint, LinkConfig, MavLink, parse_endpoint
from .modes import Flavour
from .offboard import AltitudeFrame, ModeResult, ModeStatus, Offboard
from .params import ParamClient, ParamResult, ParamStatus, ParamType
from .registry import Registry, VehicleSnapshot, VehicleState
from .signing import SigningKey, SigningKeyError
from .transport import (
    LinkUrl,
    LinkUrlField,
    MemoryTransport,
    Transport,
    memory_pair,
    parse_link_url,
)

__all__ = [
    "AltitudeFrame",
    "CommandClient",
    "CommandResult",
    "CommandStatus",
    "Endpoint",
    "EnuPoint",
    "Fleet",
    "FleetConfig",
    "Flavour",
    "GeoPoint",
    "LinkConfig",
    "LinkUrl",
    "LinkUrlField",
    "MavLink",
    "MemoryTransport",
    "ModeResult",
    "ModeStatus",
    "Offboard",
    "ParamClient",
    "ParamResult",
    "ParamStatus",
    "ParamType",
    "Registry",
    "SigningKey",
    "SigningKeyError",
    "Transport",
    "VehicleSnapshot",
    "VehicleState",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "memory_pair",
    "parse_endpoint",
    "parse_link_url",
]
