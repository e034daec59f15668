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
  max_agents: 5               # the ego fuses at most 4 CAVs
  senders: in_range           # every CAV within comm_range is on the air
  max_senders: 15
  fuse: nearest_received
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
channel:
  deadline: 100ms             # fusion deadline after capture
  medium:
    rate: 6Mbps               # 802.11p, 10 MHz: 3, 4.5, 6, 9, 12, 18, 24 or 27 Mbps
    frame_overhead: 40us      # PLCP preamble + SIGNAL; data in whole 8 us OFDM symbols
    access: edca              # broadcast CSMA/CA: AIFS, backoff, collisions (or scheduled)
    access_category: AC_BE    # AIFSN 6, CWmin 15
  stack:                      # headers on every fragment (ITS-G5): 169 B on 1,398 B
    btp: 4B
    geonetworking: 36B
    security: 93B             # signed with a digest (~140 B with a certificate)
    llc: 8B
    mac: 28B                  # 802.11 header + FCS
  background:                 # other V2X traffic: beacons (CAMs) of the stations around
    enabled: false
    range: 300m
    senders: connected        # connected vehicles, or all
    size_min: 300B
    size_max: 800B
    rate: 10Hz
  sizing:                     # how each CAV sizes its message (cosim/link/sizing.py)
    policy: fair_share        # its share of the air | fixed: the budget | dcc
    utilisation: 0.8          # fair_share: of the air before the deadline
    dcc:                      # ETSI TS 102 687 v1.2.1 LIMERIC, Table 3
      alpha: 0.016
      beta: 0.0012
      delta_max: 0.03         # ~2.7 ms of air per 100 ms at most
      delta_min: 0.0006
      g_plus_max: 0.0005
      g_minus_max: -0.00025
      cbr_target: 0.68
      update_period: 200ms
  queue:                      # what was not on the air when the next message came
    policy: drop_stale        # flushed (or carry: sent ahead of the next message)
    limit: 256                # carry: fragments queued per sender at most
  loss:
    model: physical           # none | bernoulli | gilbert_elliott | physical
    probability: 0.0          # bernoulli p, or gilbert_elliott mean loss
    burst_length: 4           # gilbert_elliott mean burst, fragments
  physical:
    environment: urban        # TR 37.885 urban path loss (highway: the highway's)
    carrier_frequency: 5.9GHz
    tx_power: 23dBm
    noise_floor: -95dBm
    shadowing: true
    geometry: true            # LOS / NLOSv / NLOS from buildings and vehicles
  latency:
    fixed: 10ms
    jitter_mean: 5ms
    jitter_side: sender       # spent before the medium (senders hand over apart) or after the air
  codec:
    precisions: [fp32, fp16, int8]   # per message, the most precise that fits the most queries
    layout: per_fragment      # or whole_message
    mtu_bytes: 1398
    query_boxes: true         # each query with its sender's box; false: centre only (paper)
    parity: 0.5               # whole messages: erasure-coded, a parity chunk per 2 data chunks
