# A straight three-lane highway in both directions, no buildings: long lines of sight,
# occlusion only by other vehicles (trucks and buses hide the lanes behind them).
name: highway
seed: 0
frame_rate: 10Hz
network:
  kind: highway
  lanes: 3
  arm_length: 1000m
  speed_limit: 110km/h
  traffic_light: false
  buildings: false
traffic:
  vehicles_per_hour: 1800     # per direction
  mix: {car: 0.65, van: 0.15, truck: 0.15, bus: 0.05}
  cav_share: 0.5
  warmup: 40s
  max_duration: 60s
agents:
  ego: auto
  comm_range: 70m
  max_agents: 5
  area_radius: 400m
evaluation:
  range: 51.2m
channel:
  physical:
    environment: highway      # TR 37.885 highway path loss: LOS, or NLOSv behind vehicles
