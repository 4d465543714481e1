"""The parts of the MAVSDK adapter (companion.io.mavsdk_vehicle.MavsdkVehicle), one job each:

- `session`: the connection's plugins, its tasks (readers restarted when they end) and every call to the
  autopilot bounded by a timeout; the MAVLink numbers used.
- `telemetry`: HEARTBEAT (mode, armed, link liveness), pose, home, landed state and the downward range,
  folded into VehicleState snapshots; the stream rates.
- `mission`: the downloaded mission kept in step with the autopilot's (MISSION_CURRENT, progress).
- `setpoints`: the setpoint stream and its watchdog while the adapter holds control.
"""
