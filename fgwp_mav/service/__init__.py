"""The edge service: configuration, the planner (telemetry -> F-GWP), the make-before-break
dispatcher, the decision log, the long-running daemon and the one-shot dispatch."""
