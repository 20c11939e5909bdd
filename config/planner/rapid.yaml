# RAPiD: K candidates from the 2-step consistency student, the IQL critic picks one.
#   nuplan run_simulation +simulation=closed_loop_reactive_agents planner=rapid planner.rapid.checkpoint=<bundle>
# where <bundle> is a folder holding teacher.pt, student.pt and critic.pt; or the three paths one by one:
#     planner.rapid.teacher_checkpoint=<teacher> planner.rapid.student_checkpoint=<student.pt> \
#     planner.rapid.critic_checkpoint=<critic.pt>          (an explicit path wins over the bundle's file)
# With a GPU and ray: worker=ray_distributed number_of_gpus_allocated_per_simulation=0.25 (4 simulations per GPU).
rapid:
  _target_: rapid_planner.nuplan.planners.RAPiDPlanner
  _convert_: 'all'

  checkpoint: null                    # bundle folder: teacher.pt, student.pt, critic.pt (or give the three below)
  teacher_checkpoint: null            # frozen DiffusionPlanner teacher (official folder or our .pt); wins over bundle
  student_checkpoint: null            # distilled consistency student (.pt, kind "student"); wins over the bundle
  critic_checkpoint: null             # IQL critic (.pt, kind "critic"); may be null with selection random / pdm / none
  num_candidates: 32                  # K, candidate trajectories per planning step
  nfe: 2                              # student network calls per candidate
  selection: critic                   # critic (argmax Q), random, pdm (PDM scorer), cascade (critic's best re-ranked by it), none
  device: auto                        # torch device; auto = cuda when this simulation was given a GPU, else cpu
  num_threads: ${number_of_cpus_allocated_per_simulation}  # torch CPU threads per simulation (null = torch default)
  seed: 0                             # noise seed of each scenario's candidates, re-seeded per scenario
  deploy_overrides: {}                # further DeployConfig fields, e.g. {clip: 1.0, skip_noise: keep} (the paper's sampler), {cascade_top: 4}, {compile_critic: true}; one field: +planner.rapid.deploy_overrides.cascade_top=4
  map_half_size_m: 120.0              # [m] half side of the map square fetched around the ego each step
