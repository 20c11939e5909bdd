"""Measurements that a learned part does its job, before any closed-loop run (`rapid diagnose …`)."""
