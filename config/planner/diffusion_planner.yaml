# The DiffusionPlanner teacher as a nuPlan planner (the baseline RAPiD is distilled from).
#   nuplan run_simulation +simulation=closed_loop_nonreactive_agents planner=diffusion_planner \
#     planner.diffusion_planner.checkpoint_path=<official folder with args.json + model.pth, or a rapid-planner .pt>
diffusion_planner:
  _target_: rapid_planner.nuplan.planners.DiffusionPlannerPlanner
  _convert_: 'all'

  checkpoint_path: ???                # official checkpoint folder (args.json + model.pth) or our single-file .pt
  device: auto                        # torch device; auto = cuda when this simulation was given a GPU, else cpu
  num_threads: ${number_of_cpus_allocated_per_simulation}  # torch CPU threads per simulation (null = torch default)
  seed: 0                             # sampling-noise seed, re-seeded per scenario (null = torch's global generator)
  state_dict_key: ema_state_dict      # weights inside an official model.pth: ema_state_dict or model
  map_half_size_m: 120.0              # [m] half side of the map square fetched around the ego each step
