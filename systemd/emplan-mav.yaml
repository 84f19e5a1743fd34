# emplan-mav daemon configuration (read by `emplan-mav run --config FILE`).
# Strict: unknown keys are errors, and every error names the line and field.
# Relative paths are relative to this file. Command-line flags override these values.

# MAVLink link: udpin:HOST:PORT (listen), udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT,
# serial:DEVICE:BAUD (e.g. serial:/dev/ttyAMA0:921600 on a flight-controller TELEM port).
connection: udpin:127.0.0.1:14550

# vehicle_system_id: 1     # the autopilot's SYSID_THISMAV (default 1)
# system_id: 1             # our own system id; default: the vehicle's
component_id: 191          # MAV_COMP_ID_ONBOARD_COMPUTER

mission: /etc/emplan-mav/mission.yaml
guidance: roll             # roll: SET_ATTITUDE_TARGET roll-only; course: GUIDED_CHANGE_HEADING

# Per-node override of the mission's QoS publishing (mavlink component or UDP JSON):
# sinks:
#   detector: {udp_json: {host: 127.0.0.1, port: 9100}}

state_dir: /var/lib/emplan-mav          # checkpoint, active mission, flights/ history (writable)
control_socket: /run/emplan-mav/control.sock
tlog: /var/lib/emplan-mav/flight.tlog
checkpoint_period_s: 5                  # seconds of vehicle time
# takeover_max_distance_m: 5000        # refuse to take control further than this from the
#                                      # mission's origin (m); null: no limit

# MAVLink 2 signing: a 32-byte key file readable only by the service user, or a passphrase
# (SHA-256, as MAVProxy's `signing setup`). Unsigned commands are then ignored.
# signing: {key_file: /etc/emplan-mav/signing.key, require_signed: true}
