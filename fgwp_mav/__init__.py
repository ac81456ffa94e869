"""fgwp-mav: exact F-GWP gateway placement and TX power for flying networks, over MAVLink."""

from .placement import METHODS, PlacementProblem, solve
from .scenario import Fap, Placement, PlacementStatus, Radio, Scenario, Venue

__version__ = "0.1.0"
__all__ = [
    "METHODS",
    "Fap",
    "Placement",
    "PlacementProblem",
    "PlacementStatus",
    "Radio",
    "Scenario",
    "Venue",
    "solve",
]
