# Smallest node set: one liveness beacon. `kalm launch` / `ros2 launch kalm_bringup heartbeat.launch.yaml`.
launch:
- arg: {name: label, default: "kalm-cell", description: "text published in every heartbeat"}
- arg: {name: period, default: "1.0", description: "seconds between heartbeats"}
- node:
    pkg: kalm_bringup
    exec: kalm_heartbeat
    name: heartbeat
    namespace: kalm
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/heartbeat.yaml"}
    - {name: label, value: "$(var label)"}
    - {name: period, value: "$(var period)"}
