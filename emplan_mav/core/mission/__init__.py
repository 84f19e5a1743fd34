"""Mission model: schema, strict parsing with line/column errors, frozen values."""

from emplan_mav.core.mission.errors import MissionError
from emplan_mav.core.mission.model import Mission
from emplan_mav.core.mission.parse import parse_mission

__all__ = ["Mission", "MissionError", "parse_mission"]
