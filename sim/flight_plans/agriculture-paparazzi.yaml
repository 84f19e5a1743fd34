# The SITL's Paparazzi flight plan for missions/agriculture-paparazzi.yaml (emplan-mav sim
# --autopilot paparazzi picks sim/flight_plans/<mission name>.yaml; docs/paparazzi.md,
# "Flying the two together"). Waypoints in ENU metres from the start (the mission's origin).
#
# Blocks 0-2 are the SITL's own before the mission's (block 0 is never reported at boot, so
# it must not be a mission block): 0 standby around the start, 1 a holding circle, 2 a
# transit circle; 3 survey = gvf_ellipse_wp(WP_SURVEY, gvf_ellipse_par.a, gvf_ellipse_par.b,
# gvf_ellipse_par.alpha) on the mission's centre; 4 land = gvf_line_wp1_wp2(WP_LAND1,
# WP_LAND2), the mission's approach line (250 N, -350 E) -> (250 N, 350 E).
#
# The settings' initial values (the airframe's GVF_ELLIPSE_A, _B, _ALPHA defines): a, b the
# mission's nominal 220 m, 160 m; alpha the mission's rotation_deg 30 in Paparazzi's terms.
# gvf_ellipse_info puts a along (cos α, -sin α) in ENU, i.e. along the bearing 90° + α, while
# the mission's a is along the bearing rotation_deg: α = 30° - 90° = -60° = -1.0472 rad (not
# +0.5236: that ellipse would have a along the bearing 120°). gvf_control.s = 1 (gvf_init):
# clockwise, the mission's direction: cw. MAVLink can write neither alpha nor the centre.
#
# The deroute at 20 s is the operator's, from the GCS, once the daemon listens (the daemon
# never takes the flight plan into the mission's blocks; SCRIPT_CURRENT announces it).
waypoints:
  STDBY: {x_m: 0.0, y_m: 0.0}
  HOLD: {x_m: 0.0, y_m: 0.0}
  TRANSIT: {x_m: 0.0, y_m: 0.0}
  SURVEY: {x_m: 0.0, y_m: 0.0}
  LAND1: {x_m: -350.0, y_m: 250.0}
  LAND2: {x_m: 350.0, y_m: 250.0}
settings:
  gvf_ellipse_par.a: 220.0
  gvf_ellipse_par.b: 160.0
  gvf_ellipse_par.alpha: -1.0472
blocks:
  - {name: standby, circle: STDBY, radius_m: 80}
  - {name: hold, circle: HOLD, radius_m: 80}
  - {name: transit, circle: TRANSIT, radius_m: 120}
  - {name: survey, gvf_ellipse: SURVEY}
  - {name: land, gvf_line: [LAND1, LAND2]}
deroutes:
  - {at_s: 20, block: survey}
