"""The offline lab: simulated flights, campaigns, their reports and replays.

Beside the daemon (``emplan_mav.shell``), never under it: the lab may use the daemon's
modules, the core and the SITL (``emplan_sim``); the daemon's modules never import the lab
(``tests/test_quality.py`` checks it).
"""
