"""The scenarios: nominal controllers, definitions, offline runs, metrics, logs."""
