"""models/diffusion_planner"""
