# A 3x3-block urban grid (4x4 signalised junctions), one building per block: short
# sight lines, frequent NLOS between agents, cross traffic hidden at every corner.
name: urban_grid
seed: 0
frame_rate: 10Hz
network:
  kind: grid
  lanes: 1
  grid_blocks: 3
  block_length: 120m
  speed_limit: 40km/h
  traffic_light: true
  buildings: true
  building_setback: 4m
  building_height: 18m
traffic:
  vehicles_per_hour: 250      # per entry edge on the boundary
  mix: {car: 0.75, van: 0.15, truck: 0.05, bus: 0.05}
  cav_share: 0.5
  warmup: 60s
  max_duration: 120s
agents:
  ego: auto
  comm_range: 70m
  max_agents: 5
  area_radius: 100m
evaluation:
  range: 51.2m
channel:
  physical:
    environment: urban        # TR 37.885 urban path loss, NLOS behind buildings
