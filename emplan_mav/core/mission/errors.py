"""Errors whose fault lies with the mission's author (:class:`MissionError`, defined in
``core/errors.py`` beside the strict YAML reader that raises it)."""

from __future__ import annotations

from emplan_mav.core.errors import MissionError as MissionError  # noqa: PLC0414

__all__ = ["MissionError"]
