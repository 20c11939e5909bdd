# interPlan scenario filter written by `rapid interplan-suite` from data/synthetic (split test): low_traffic_density 10, medium_traffic_density 10, high_traffic_density 10
_target_: interplan.planning.scenario_builder.benchmark_scenario_filter.BenchmarkScenarioFilter
_convert_: all
scenario_types: null
scenario_tokens:
- 43a48db6eca92484-dlgloc
- 80cb5136b1bb43d3-dlgloa
- 59dba7c5eccc72ab-dlglom
- 419b8c9c613bba59-dlgroc
- b1e25803dfe2c107-dlgroa
- edf56706a523854e-dlgrom
- fe99f83f1ac38136-dlgloc
- 71aa6de1f8bd057d-dlgloa
- 4622c3a89d2c77e3-dlglom
- 1c446e26c1118b17-dlgloc
- 7bbba660a187fe05-dmgroc
- 0f350d3b06eab2d6-dmgroa
- 08fc32b7ea4b6d34-dmgrom
- 703d86d87996eed8-dmgroc
- c7e95a95f4113d9a-dmgroa
- 7d75e4f034dbf93b-dmglom
- 66b6410306458a62-dmgloc
- 91d4f5e6042a5f95-dmgloa
- e94897b921eb85ae-dmglom
- cde54d822c9e185c-dmgroc
- 8adb055901ae5e4a-dhgroc
- 82e530439fab0883-dhgroa
- 16c2274bab501699-dhglom
- 234864cf49ceae2c-dhgloc
- d04ece951ff66d18-dhgloa
- ddc70cc8931c025f-dhglom
- 2b39174c14e80010-dhgroc
- d725a34752ff704f-dhgloa
- c3028daf1c0fbdb8-dhgrom
- 747420403181012f-dhgroc
log_names:
- 2021.07.01.16.20.00_veh-13_00050_01750
- 2021.07.01.16.30.00_veh-13_00051_01751
- 2021.07.01.16.40.00_veh-13_00052_01752
- 2021.07.01.17.10.00_veh-13_00055_01755
- 2021.07.01.17.20.00_veh-13_00056_01756
- 2021.07.01.17.30.00_veh-13_00057_01757
- 2021.07.01.17.50.00_veh-13_00059_01759
- 2021.07.01.18.00.00_veh-13_00060_01760
- 2021.07.01.18.20.00_veh-13_00062_01762
- 2021.07.01.18.30.00_veh-13_00063_01763
- 2021.07.01.18.40.00_veh-13_00064_01764
- 2021.07.01.18.50.00_veh-13_00065_01765
- 2021.07.01.19.00.00_veh-13_00066_01766
- 2021.07.01.19.10.00_veh-13_00067_01767
- 2021.07.01.19.20.00_veh-13_00068_01768
- 2021.07.01.19.30.00_veh-13_00069_01769
map_names: null
num_scenarios_per_type: null
limit_total_scenarios: null
timestamp_threshold_s: null
ego_displacement_minimum_m: null
ego_start_speed_threshold: null
ego_stop_speed_threshold: null
speed_noise_tolerance: null
expand_scenarios: false
remove_invalid_goals: false
shuffle: false
modifications:
  accel_max: 1
  decel_max: 2
  scenario_specifics: null
  modification_details_dictionary:
    08fc32b7ea4b6d34:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664106.17, 3996362.82
        straight: null
    0f350d3b06eab2d6:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664054.33, 3996215.31
        straight: null
    16c2274bab501699:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664552.54, 3995895.18
        right: null
        straight: null
    1c446e26c1118b17:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 663944.4, 3995945.27
        right: null
        straight: null
    234864cf49ceae2c:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    2b39174c14e80010:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664420.4, 3996425.32
        straight: null
    419b8c9c613bba59:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664238.22, 3995957.07
        straight: null
    43a48db6eca92484:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664027.53, 3996192.88
        right: null
        straight: null
    4622c3a89d2c77e3:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    59dba7c5eccc72ab:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664175.27, 3996243.09
        right: null
        straight: null
    66b6410306458a62:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664027.53, 3996192.88
        right: null
        straight: null
    703d86d87996eed8:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664186.42, 3996651.89
        straight: null
    71aa6de1f8bd057d:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    747420403181012f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664186.42, 3996651.89
        straight: null
    7bbba660a187fe05:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664420.4, 3996425.32
        straight: null
    7d75e4f034dbf93b:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664235.19, 3996555.58
        right: null
        straight: null
    80cb5136b1bb43d3:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664085.82, 3996033.19
        right: null
        straight: null
    82e530439fab0883:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664553.26, 3995898.67
        straight: null
    8adb055901ae5e4a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 663924.6, 3996020.64
        straight: null
    91d4f5e6042a5f95:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664085.82, 3996033.19
        right: null
        straight: null
    b1e25803dfe2c107:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 663924.6, 3996020.64
        straight: null
    c3028daf1c0fbdb8:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664106.17, 3996362.82
        straight: null
    c7e95a95f4113d9a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 663754.81, 3996148.99
        straight: null
    cde54d822c9e185c:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664238.22, 3995957.07
        straight: null
    d04ece951ff66d18:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    d725a34752ff704f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664057.7, 3996214.38
        right: null
        straight: null
    ddc70cc8931c025f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 663944.4, 3995945.27
        right: null
        straight: null
    e94897b921eb85ae:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664175.27, 3996243.09
        right: null
        straight: null
    edf56706a523854e:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664553.26, 3995898.67
        straight: null
    fe99f83f1ac38136:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664552.54, 3995895.18
        right: null
        straight: null
