"""cosim: a bandwidth-aware V2V co-simulator for cooperative perception.

SUMO drives the traffic, each connected vehicle senses the scene with a ray-cast
LiDAR and runs the CoCMT single-agent stage, its top-k object queries travel as
real packets through a channel model and a Zenoh session, and the ego fuses what
arrived in time. Coordinates: x forward, y left, z up, metres; yaw in radians,
counter-clockwise from +x.
"""

__version__ = "0.1.0"
