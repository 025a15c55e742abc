"""logs: recordings of runs and of real flights.

* `logs.recorder.Recorder` - one MCAP file per run (zstd chunks, Foxglove protobuf display
  channels + lossless JSON channels per nav message type; survives a killed writer).
* `logs.reader.read_flight` - the exact nav.messages objects back, `recover=True` for a
  truncated file.
* `logs.schemas` - the file layout: topics, schemas, time base, conversions.
* `logs.mavlink_bridge.MavlinkBridge` - the estimate as GPS_INPUT (ArduPilot) / ODOMETRY (PX4).
* `logs.tlog_import.import_log` - ArduPilot .tlog / .bin and PX4 .ulg -> nav messages (and MCAP),
  with GPS-denied windows for replay.
* `logs.tum` - trajectories as TUM files (evo and other SLAM tools).
* `logs.sitl` - fly a real ArduPilot SITL (found outside the package) and record its logs.

Modules are imported explicitly (the MAVLink bridge sets MAVLINK20 for pymavlink, so importing
this package alone must not pull it in).
"""
