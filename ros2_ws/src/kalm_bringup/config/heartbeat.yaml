/kalm/heartbeat:
  ros__parameters:
    period: 1.0
    label: "kalm-cell"
