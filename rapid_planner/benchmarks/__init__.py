"""`rapid bench …` benchmarks: `rapid_planner.cli` builds their options, each module runs one."""
