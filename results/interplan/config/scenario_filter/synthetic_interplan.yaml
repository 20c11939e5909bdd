# interPlan scenario filter written by `rapid interplan-suite` from data/synthetic (split test): low_traffic_density 10, medium_traffic_density 10, high_traffic_density 10, approaching_construction_zone 10, avoid_crashed_cars 10, jaywalking_pedestrian 10, nudge_around_parked_vehicle 10, overtake_parked_vehicle 10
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
- 9daee56e613cd3fe-s0
- 989bc92c2c74e6cd-s0
- 6676415ea5d63a05-s0
- 88bb2fafee0e10a7-s0
- 93435f208deb4689-s0
- ff5a61469146514f-s0
- 0d5b3a8bfd5dd5ee-s0
- 2576ef00c8d2ef8d-s0
- 5906b0ef57e9195a-s0
- b3b2fda6794183b7-s0
- 608844b78bfed7b4-s0
- c95f245da7f9ddac-s0
- 11e820c8aaa03b0e-s0
- cb4ad37259c041d8-s0
- 4485eecc5ae1c18d-s0
- bafd44c9000ce485-s0
- 4c69519d066eff57-s0
- 9e7913f4e57f2a7a-s0
- a44cf5335666f0eb-s0
- c35a46b44474a3f2-s0
- 8f769219d5b8cc86-s0
- 5721bac9fa69448b-s0
- 9d16e7e94c1b963c-s0
- dfe89fc9a75609f6-s0
- c969bf7ed7e4ddbf-s0
- 8f1b77afc8937919-s0
- d7af00f7e9251a30-s0
- 74f7ddb6b23d7ec7-s0
- 35487024ec8cd1c9-s0
- 0088138c7fb7eb26-s0
- 2ecd5fa9ee247255-s0
- d4300a7048ace692-s0
- 5a63c0998afb172f-s0
- 3c325a496d942654-s0
- aaf1bb9ca4f7dd0a-s0
- 57b2d956ca56113d-s0
- 650bf91e9eb51bdd-s0
- d1c37c820d4a9974-s0
- 7cdcf317b1099d59-s0
- fb921e152ca71135-s0
- 6a2866d58b55e639-s0
- 39e224d0428a1a4f-s0
- d551454a58f83a74-s0
- afbbe60c62687cf3-s0
- 99a2417081c01fd2-s0
- fa4ba03e7cf05bfd-s0
- 6be4db295f235877-s0
- 8effb0de9158e0ac-s0
- 76356e3f5d34fe54-s0
- c8eace603ae560b7-s0
log_names:
- 2021.07.01.16.20.00_veh-13_00050_01750
- 2021.07.01.16.30.00_veh-13_00051_01751
- 2021.07.01.16.40.00_veh-13_00052_01752
- 2021.07.01.16.50.00_veh-13_00053_01753
- 2021.07.01.17.00.00_veh-13_00054_01754
- 2021.07.01.17.10.00_veh-13_00055_01755
- 2021.07.01.17.20.00_veh-13_00056_01756
- 2021.07.01.17.30.00_veh-13_00057_01757
- 2021.07.01.17.50.00_veh-13_00059_01759
- 2021.07.01.18.00.00_veh-13_00060_01760
- 2021.07.01.18.10.00_veh-13_00061_01761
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
    43a48db6eca92484:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664027.53, 3996192.88
        right: null
        straight: null
    80cb5136b1bb43d3:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664085.82, 3996033.19
        right: null
        straight: null
    59dba7c5eccc72ab:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664175.27, 3996243.09
        right: null
        straight: null
    419b8c9c613bba59:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664238.22, 3995957.07
        straight: null
    b1e25803dfe2c107:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 663924.6, 3996020.64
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
    71aa6de1f8bd057d:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    4622c3a89d2c77e3:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    1c446e26c1118b17:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 663944.4, 3995945.27
        right: null
        straight: null
    7bbba660a187fe05:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664420.4, 3996425.32
        straight: null
    0f350d3b06eab2d6:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664054.33, 3996215.31
        straight: null
    08fc32b7ea4b6d34:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664106.17, 3996362.82
        straight: null
    703d86d87996eed8:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664186.42, 3996651.89
        straight: null
    c7e95a95f4113d9a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 663754.81, 3996148.99
        straight: null
    7d75e4f034dbf93b:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664235.19, 3996555.58
        right: null
        straight: null
    66b6410306458a62:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664027.53, 3996192.88
        right: null
        straight: null
    91d4f5e6042a5f95:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664085.82, 3996033.19
        right: null
        straight: null
    e94897b921eb85ae:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664175.27, 3996243.09
        right: null
        straight: null
    cde54d822c9e185c:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664238.22, 3995957.07
        straight: null
    8adb055901ae5e4a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 663924.6, 3996020.64
        straight: null
    82e530439fab0883:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664553.26, 3995898.67
        straight: null
    16c2274bab501699:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664552.54, 3995895.18
        right: null
        straight: null
    234864cf49ceae2c:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    d04ece951ff66d18:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664125.55, 3996131.78
        right: null
        straight: null
    ddc70cc8931c025f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 663944.4, 3995945.27
        right: null
        straight: null
    2b39174c14e80010:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664420.4, 3996425.32
        straight: null
    d725a34752ff704f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: 664057.7, 3996214.38
        right: null
        straight: null
    c3028daf1c0fbdb8:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664106.17, 3996362.82
        straight: null
    747420403181012f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: 664186.42, 3996651.89
        straight: null
    9daee56e613cd3fe:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664234.378
            - 3996273.552
          - - 664232.261
            - 3996272.061
          - - 664230.144
            - 3996270.57
          - - 664228.027
            - 3996269.079
          - - 664225.91
            - 3996267.587
          - - 664223.562
            - 3996266.73
          - - 664221.213
            - 3996265.873
          - - 664218.865
            - 3996265.015
          - - 664216.516
            - 3996264.158
          - - 664214.168
            - 3996263.301
          - - 664211.82
            - 3996262.444
          - - 664209.471
            - 3996261.586
          - - 664207.123
            - 3996260.729
    989bc92c2c74e6cd:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664290.246
            - 3996112.974
          - - 664288.129
            - 3996111.483
          - - 664286.012
            - 3996109.991
          - - 664283.895
            - 3996108.5
          - - 664281.778
            - 3996107.009
          - - 664279.43
            - 3996106.151
          - - 664277.081
            - 3996105.294
          - - 664274.733
            - 3996104.437
          - - 664272.384
            - 3996103.58
          - - 664270.036
            - 3996102.722
          - - 664267.687
            - 3996101.865
          - - 664265.339
            - 3996101.008
          - - 664262.991
            - 3996100.151
    6676415ea5d63a05:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 663969.799
            - 3996162.922
          - - 663971.916
            - 3996164.413
          - - 663974.033
            - 3996165.904
          - - 663976.15
            - 3996167.396
          - - 663978.267
            - 3996168.887
          - - 663980.615
            - 3996169.744
          - - 663982.964
            - 3996170.601
          - - 663985.312
            - 3996171.459
          - - 663987.661
            - 3996172.316
          - - 663990.009
            - 3996173.173
          - - 663992.357
            - 3996174.03
          - - 663994.706
            - 3996174.888
          - - 663997.054
            - 3996175.745
    88bb2fafee0e10a7:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664371.596
            - 3995927.253
          - - 664369.144
            - 3995928.115
          - - 664366.709
            - 3995929.0
          - - 664364.29
            - 3995929.91
          - - 664361.888
            - 3995930.845
          - - 664359.419
            - 3995931.135
          - - 664356.953
            - 3995931.451
          - - 664354.49
            - 3995931.793
          - - 664352.031
            - 3995932.16
          - - 664349.574
            - 3995932.55
          - - 664347.12
            - 3995932.962
          - - 664344.668
            - 3995933.395
          - - 664342.218
            - 3995933.846
    93435f208deb4689:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664323.749
            - 3996222.819
          - - 664321.186
            - 3996222.438
          - - 664318.625
            - 3996222.045
          - - 664316.069
            - 3996221.642
          - - 664313.519
            - 3996221.227
          - - 664311.038
            - 3996221.473
          - - 664308.556
            - 3996221.707
          - - 664306.07
            - 3996221.929
          - - 664303.584
            - 3996222.14
          - - 664301.099
            - 3996222.339
          - - 664298.613
            - 3996222.528
          - - 664296.126
            - 3996222.705
          - - 664293.638
            - 3996222.871
    ff5a61469146514f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664915.447
            - 3995814.808
          - - 664913.121
            - 3995815.933
          - - 664910.782
            - 3995817.041
          - - 664908.427
            - 3995818.129
          - - 664906.055
            - 3995819.195
          - - 664903.567
            - 3995819.568
          - - 664901.075
            - 3995819.913
          - - 664898.578
            - 3995820.228
          - - 664896.077
            - 3995820.512
          - - 664893.573
            - 3995820.764
          - - 664891.065
            - 3995820.985
          - - 664888.555
            - 3995821.174
          - - 664886.044
            - 3995821.331
    0d5b3a8bfd5dd5ee:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664158.291
            - 3996172.455
          - - 664157.033
            - 3996170.192
          - - 664155.776
            - 3996167.928
          - - 664154.518
            - 3996165.664
          - - 664153.261
            - 3996163.401
          - - 664151.519
            - 3996161.607
          - - 664149.777
            - 3996159.814
          - - 664148.035
            - 3996158.021
          - - 664146.293
            - 3996156.227
          - - 664144.552
            - 3996154.434
          - - 664142.81
            - 3996152.64
          - - 664141.068
            - 3996150.847
          - - 664139.326
            - 3996149.054
    2576ef00c8d2ef8d:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664339.385
            - 3996358.917
          - - 664338.127
            - 3996356.653
          - - 664336.87
            - 3996354.389
          - - 664335.612
            - 3996352.126
          - - 664334.355
            - 3996349.862
          - - 664332.613
            - 3996348.069
          - - 664330.871
            - 3996346.275
          - - 664329.129
            - 3996344.482
          - - 664327.387
            - 3996342.689
          - - 664325.646
            - 3996340.895
          - - 664323.904
            - 3996339.102
          - - 664322.162
            - 3996337.308
          - - 664320.42
            - 3996335.515
    5906b0ef57e9195a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664152.174
            - 3996549.641
          - - 664150.855
            - 3996547.412
          - - 664149.535
            - 3996545.184
          - - 664148.216
            - 3996542.956
          - - 664146.897
            - 3996540.727
          - - 664146.228
            - 3996538.318
          - - 664145.56
            - 3996535.91
          - - 664144.891
            - 3996533.501
          - - 664144.222
            - 3996531.092
          - - 664143.553
            - 3996528.683
          - - 664142.885
            - 3996526.274
          - - 664142.216
            - 3996523.865
          - - 664141.547
            - 3996521.456
    b3b2fda6794183b7:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: approaching_construction_zone
          cones:
          - - 664067.993
            - 3996220.246
          - - 664068.012
            - 3996222.835
          - - 664068.03
            - 3996225.425
          - - 664068.048
            - 3996228.014
          - - 664068.067
            - 3996230.604
          - - 664068.735
            - 3996233.013
          - - 664069.404
            - 3996235.422
          - - 664070.073
            - 3996237.831
          - - 664070.742
            - 3996240.239
          - - 664071.41
            - 3996242.648
          - - 664072.079
            - 3996245.057
          - - 664072.748
            - 3996247.466
          - - 664073.417
            - 3996249.875
    608844b78bfed7b4:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664231.703
            - 3996270.82
            - -2.242
          - - 664226.297
            - 3996269.591
            - 2.592
    c95f245da7f9ddac:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664292.825
            - 3996112.159
            - -2.242
          - - 664287.419
            - 3996110.931
            - 2.592
    11e820c8aaa03b0e:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 663972.215
            - 3996165.56
            - 0.9
          - - 663977.621
            - 3996166.788
            - -0.55
    cb4ad37259c041d8:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664365.485
            - 3995928.813
            - -2.689
          - - 664360.094
            - 3995930.096
            - 2.121
    4485eecc5ae1c18d:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664140.972
            - 3996203.332
            - -2.255
          - - 664135.557
            - 3996202.132
            - 2.598
    bafd44c9000ce485:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664914.191
            - 3995816.115
            - -2.776
          - - 664908.898
            - 3995817.772
            - 2.077
    4c69519d066eff57:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664156.968
            - 3996168.725
            - -1.792
          - - 664152.634
            - 3996165.268
            - 3.042
    9e7913f4e57f2a7a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664340.496
            - 3996357.693
            - -1.792
          - - 664336.162
            - 3996354.235
            - 3.042
    a44cf5335666f0eb:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664140.2
            - 3996510.436
            - -1.292
          - - 664138.054
            - 3996505.324
            - -2.742
    c35a46b44474a3f2:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: avoid_crashed_cars
          stopped_vehicle:
          - - 664070.198
            - 3996234.355
            - 1.85
          - - 664072.343
            - 3996239.467
            - 0.4
    8f769219d5b8cc86:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664226.894
            - 3996272.311
            - 664230.837
            - 3996261.508
            - null
    5721bac9fa69448b:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 663971.202
            - 3996161.943
            - 663967.258
            - 3996172.746
            - null
    9d16e7e94c1b963c:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 663993.485
            - 3996030.971
            - 663982.682
            - 3996027.028
            - null
    dfe89fc9a75609f6:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 663952.673
            - 3996116.53
            - 663963.476
            - 3996120.473
            - null
    c969bf7ed7e4ddbf:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664282.535
            - 3995947.319
            - 664280.251
            - 3995936.048
            - null
    8f1b77afc8937919:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664914.508
            - 3995819.159
            - 664912.411
            - 3995807.852
            - null
    d7af00f7e9251a30:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664154.735
            - 3996170.804
            - 664162.985
            - 3996162.792
            - null
    74f7ddb6b23d7ec7:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664204.155
            - 3996521.614
            - 664211.318
            - 3996530.611
            - null
    35487024ec8cd1c9:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664328.401
            - 3996349.617
            - 664336.65
            - 3996341.605
            - null
    0088138c7fb7eb26:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: jaywalking_pedestrian
          pedestrian:
          - - 664146.606
            - 3996544.912
            - 664157.687
            - 3996541.836
            - null
    2ecd5fa9ee247255:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 663992.756
            - 3996027.429
            - 1.951
    d4300a7048ace692:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 664158.792
            - 3996567.039
            - -0.741
    5a63c0998afb172f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 664329.312
            - 3996402.924
            - -0.843
    3c325a496d942654:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 663992.89
            - 3996027.061
            - 1.951
    aaf1bb9ca4f7dd0a:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 663949.411
            - 3996131.007
            - -1.191
    57b2d956ca56113d:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 664156.572
            - 3996569.195
            - -0.741
    650bf91e9eb51bdd:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 664334.198
            - 3996397.307
            - -0.802
    d1c37c820d4a9974:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 663758.624
            - 3996073.341
            - 2.901
    7cdcf317b1099d59:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 664143.285
            - 3996552.015
            - -1.812
    fb921e152ca71135:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: nudge_around_parked_vehicle
          stopped_vehicle:
          - - 664208.216
            - 3996263.47
            - -2.762
    6a2866d58b55e639:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664151.1
            - 3996086.939
            - 1.921
    39e224d0428a1a4f:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 663981.603
            - 3996020.223
            - 2.391
    d551454a58f83a74:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664107.435
            - 3996380.45
            - 1.3
    afbbe60c62687cf3:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664152.027
            - 3996084.399
            - 1.921
    99a2417081c01fd2:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664109.458
            - 3996190.808
            - -1.221
    fa4ba03e7cf05bfd:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664063.238
            - 3996157.111
            - -2.359
    6be4db295f235877:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 663978.929
            - 3996022.69
            - 2.406
    8effb0de9158e0ac:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664109.253
            - 3996386.999
            - 1.3
    76356e3f5d34fe54:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 664150.668
            - 3996088.12
            - 1.921
    c8eace603ae560b7:
      extra_agents_to_spawn: []
      roadblock_locations_to_spawn_agents: []
      goal:
        left: null
        right: null
        straight: null
      special_scenario:
        '0':
          type: overtake_parked_vehicle
          stopped_vehicle:
          - - 663983.057
            - 3996051.52
            - 1.921
