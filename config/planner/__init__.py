"""hydra configs (found through `pkg://rapid_planner.config`)."""
