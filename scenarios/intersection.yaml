# A signalised 4-way urban intersection: two lanes each way, 200 m arms, buildings on
# the four corners so that vehicles occlude each other and buildings hide cross traffic.
name: intersection
seed: 0
frame_rate: 10Hz
network:
  kind: intersection
  lanes: 2
  arm_length: 200m
  speed_limit: 50km/h
  traffic_light: true
  buildings: true
  building_setback: 4m
  building_height: 15m
  building_depth: 40m
traffic:
  vehicles_per_hour: 700      # per entry arm
  mix: {car: 0.7, van: 0.15, truck: 0.1, bus: 0.05}
  cav_share: 0.5
  warmup: 40s
  max_duration: 120s
agents:
  ego: auto
  comm_range: 70m
  max_agents: 5
  area_radius: 60m
lidar:
  beams: 32
  fov_up: 15deg
  fov_down: -25deg
  azimuth_step: 0.2deg
  range: 120m
  range_noise: 0.02m
  dropout: 0.05
evaluation:
  range: 51.2m
  visible_only: false
