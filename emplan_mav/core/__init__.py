"""The pure, synchronous core.

Nothing under ``emplan_mav.core`` imports asyncio, pymavlink, sockets, ``time`` or reads
files: every input arrives as an argument (typed records, the mission, and ``t_s`` on the
vehicle clock) and every output is a returned value.
"""
