# nuPlan's trainval split in the layout the devkit documents ($NUPLAN_DATA_ROOT/nuplan-v1.1/splits/trainval);
# Val14 is drawn from its val logs. The devkit's own `scenario_builder=nuplan` reads .../nuplan-v1.1/trainval.
_target_: nuplan.planning.scenario_builder.nuplan_db.nuplan_scenario_builder.NuPlanScenarioBuilder
_convert_: 'all'

data_root: ${oc.env:NUPLAN_DATA_ROOT}/nuplan-v1.1/splits/trainval
map_root: ${oc.env:NUPLAN_MAPS_ROOT}
sensor_root: ${oc.env:NUPLAN_DATA_ROOT}/nuplan-v1.1/sensor_blobs

db_files: null                        # if db file(s) exist locally, the data_root is ignored
map_version: nuplan-maps-v1.0
include_cameras: false

max_workers: null
verbose: ${verbose}

defaults:
  - vehicle_parameters: nuplan_vehicle_parameters
  - scenario_mapping: nuplan_scenario_mapping
