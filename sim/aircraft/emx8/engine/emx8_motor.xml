<?xml version="1.0"?>
<!--
  emplan-mav: outrunner for the emx8 model (a 2820-size 800 KV class motor on 4S).
  JSBSim FGBrushLessDCMotor "three constant" model: Kv, coil resistance, no-load current.
  maxvolts is the full-charge 4S voltage; the bridge scales the throttle by the
  battery's terminal voltage so that the motor sees throttle * V_batt.
-->
<brushless_dc_motor name="emx8 800KV">
  <velocityconstant> 800 </velocityconstant>
  <coilresistance> 0.060 </coilresistance>
  <noloadcurrent> 0.6 </noloadcurrent>
  <maxvolts> 16.8 </maxvolts>
</brushless_dc_motor>
