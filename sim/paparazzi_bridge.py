"""The SITL as a Paparazzi fixed-wing: the bridge with Paparazzi's MAVLink module and GVF.

The same aircraft, battery, wind, payload, inner loops, fault layer and lockstep as the
ArduPlane profile (:class:`~emplan_sim.bridge.Bridge`); what differs is what speaks on the
link (:class:`~emplan_sim.paparazzi_endpoint.PaparazziEndpoint`) and where the roll demand
comes from: the flight plan's current block, navigated at 4 Hz
(:class:`~emplan_sim.paparazzi_nav.GvfNavigator`), never the link's commands. Airspeed:
the cruise airspeed is held by the inner loops' energy control (Paparazzi's own throttle
and pitch loops, ``v_ctl``, are not read nor modelled). Altitude: the start altitude.

docs/paparazzi.md rows "The navigation loop", "The GVF law and its gains", "The flight
plan".
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace

from emplan_sim import autopilot as ap
from emplan_sim.bridge import Bridge
from emplan_sim.mavlink_endpoint import Transport
from emplan_sim.paparazzi_blocks import BlockManager
from emplan_sim.paparazzi_endpoint import MISSION_TIMEOUT_S, PaparazziEndpoint
from emplan_sim.paparazzi_nav import (
    DEFAULT_FLIGHT_PLAN,
    GVF_CONTROL_DEFAULTS,
    GVF_LINE_DEFAULTS,
    FlightPlan,
    GvfNavigator,
)
from emplan_sim.paparazzi_params import (
    GVF_ELLIPSE_DEFAULTS,
    GVF_MODULE_SETTINGS,
    ParamTable,
)
from emplan_sim.payload import PowerTable, QosParam
from emplan_sim.scenario import Scenario


class PaparazziBridge(Bridge):
    """A Paparazzi fixed-wing in AUTO2 flying ``flight_plan`` from block 0."""

    def __init__(self, scenario: Scenario, transport: Transport | None = None, *,
                 flight_plan: FlightPlan = DEFAULT_FLIGHT_PLAN, ac_id: int = 1,
                 settings: Sequence[str] = GVF_MODULE_SETTINGS,
                 power_table: PowerTable | None = None,
                 qos_params: tuple[QosParam, ...] | None = None,
                 tap: Callable[[bytes], None] | None = None,
                 model: str = "emx8", cutoff_v: float | None = None) -> None:
        super().__init__(scenario, transport, power_table=power_table,
                         qos_params=qos_params, tap=tap, model=model, cutoff_v=cutoff_v)
        self.flight_plan = flight_plan
        self.settings = ParamTable(settings, ac_id,
                                   {**GVF_ELLIPSE_DEFAULTS, **GVF_CONTROL_DEFAULTS,
                                    **GVF_LINE_DEFAULTS, **flight_plan.settings})
        #: the operator's deroutes not yet made (docs/paparazzi.md row "The operator's
        #: deroute"), by time
        self._deroutes = sorted(flight_plan.deroutes, key=lambda d: d.at_s)
        self.blocks = BlockManager(flight_plan.block_names, ac_id, MISSION_TIMEOUT_S)
        self.navigator = GvfNavigator(flight_plan, self.settings, self.params)
        st = scenario.start
        self.endpoint = PaparazziEndpoint(
            self._transport, self, self.payload, settings=self.settings, blocks=self.blocks,
            origin_lat_deg=st.lat_deg, origin_lon_deg=st.lon_deg,
            origin_hmsl_m=st.ground_amsl_m, system_id=ac_id,
            payload_component_id=scenario.payload.component_id, tap=tap)
        # the altitude and airspeed held: the start's, the cruise (not GUIDED: no slews)
        self.nav = replace(self.nav, mode=ap.PlaneMode.AUTO, home_alt_m=self.nav.guided_alt_m)

    def nav_target(self) -> ap.InnerTarget:
        """The flight plan's roll setpoint, new at each navigation cycle, held between."""
        s = self.state
        while self._deroutes and self.t_s + 1e-9 >= self._deroutes[0].at_s:
            d = self._deroutes.pop(0)  # the GCS's deroute: nav_goto_block, as SCRIPT_ITEM's
            self.blocks.goto_block(self.t_s, self.flight_plan.block_index(d.block))
        if self.navigator.due(self.t_s):
            self.navigator.step(self.t_s, self.blocks.nav_block, self._nav_input(),
                                s.pitch_rad, s.airspeed_mps)
        return ap.InnerTarget(self.navigator.roll_rad, self.nav.home_alt_m,
                              self.nav.airspeed_target_mps)

    @property
    def block_name(self) -> str:
        return self.flight_plan.blocks[self.blocks.nav_block].name

    def truth_row(self) -> dict[str, float | str]:
        row = super().truth_row()
        row["mode"] = "AUTO2"
        row["block"] = self.block_name
        return row
