"""The decoding floor of ``emplan-mav bench daemon``: a process that only receives and decodes.

``python -m emplan_mav.bench.floor CONNECTION CLOCK_FILE`` opens the daemon's link (a
``udpin`` URL), asks the vehicle for the daemon's streams at the daemon's rates
(``STREAM_RATES_HZ``, and stops ``STREAMS_STOPPED``) once it hears its heartbeat, sends a
heartbeat of its own each wall second, and feeds every datagram through the daemon's codec
and decoder, with nothing behind them: no engine, no guidance, no planner, no logging. Its
CPU per simulated second is what receiving and decoding the streams the daemon needs costs
in Python with asyncio, the floor under the daemon's own figure. It writes the vehicle time
it has seen (s) to ``CLOCK_FILE`` once a wall second, so the bench can normalise by it.
"""

from __future__ import annotations

import asyncio
import contextlib
import sys
from pathlib import Path

from emplan_mav.shell.daemon import MAV_COMP_ID_AUTOPILOT1, STREAM_RATES_HZ, STREAMS_STOPPED
from emplan_mav.shell.link.codec import Codec, message_id
from emplan_mav.shell.link.decode import Decoder
from emplan_mav.shell.link.transport import open_link

VEHICLE_SYSTEM_ID = 1


async def _run(url: str, clock_file: Path) -> None:
    link = await open_link(url)
    codec = Codec(system_id=VEHICLE_SYSTEM_ID, accept_systems=[VEHICLE_SYSTEM_ID],
                  datagram=True, decode_ids=Decoder.DECODED_IDS)
    decoder = Decoder(vehicle_system_id=VEHICLE_SYSTEM_ID)
    asked = False

    async def beat() -> None:
        while True:
            link.send(codec.heartbeat())
            t = decoder.clock.t_s
            clock_file.write_text(f"{0.0 if t is None else t:.3f}\n")
            await asyncio.sleep(1.0)

    task = asyncio.create_task(beat())
    try:
        while True:
            for msg in codec.feed(await link.recv()):
                decoder.decode(msg)
                if not asked and msg.name == "HEARTBEAT" and decoder.is_autopilot(msg):
                    link.accept_sender()
                    asked = True
                    stopped = ((n, 0.0) for n in STREAMS_STOPPED)
                    for name, hz in [*STREAM_RATES_HZ.items(), *stopped]:
                        link.send(codec.set_message_interval(
                            VEHICLE_SYSTEM_ID, MAV_COMP_ID_AUTOPILOT1, message_id(name), hz))
    finally:
        task.cancel()
        link.close()


def main(argv: list[str]) -> int:
    url, clock_file = argv
    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(_run(url, Path(clock_file)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
