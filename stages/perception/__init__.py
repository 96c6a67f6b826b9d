"""Perception backends: detection (`detection`) and tracking (`deepsort`)."""
