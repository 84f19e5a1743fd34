"""emplan-mav: energy-aware mission planner for small electric fixed-wing UAVs."""

__version__ = "0.1.0"
