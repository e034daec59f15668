"""The road surface raster: asphalt where lanes are, markings on their edges, dashes between lanes."""

from __future__ import annotations

import numpy as np
import pytest

from cosim.scene.ground import ASPHALT, DASH_M, DASH_PERIOD_M, MARKING, OFF_ROAD, ground_map

# A two-lane edge each way along x (lanes 3.2 m wide, right-hand traffic, as netconvert
# writes them) and a junction square at its east end.
NET = """<net>
  <edge id="E_in" from="E" to="C">
    <lane id="E_in_0" index="0" width="3.20" shape="100.00,4.80 10.00,4.80"/>
    <lane id="E_in_1" index="1" width="3.20" shape="100.00,1.60 10.00,1.60"/>
  </edge>
  <edge id="E_out" from="C" to="E">
    <lane id="E_out_0" index="0" width="3.20" shape="10.00,-4.80 100.00,-4.80"/>
    <lane id="E_out_1" index="1" width="3.20" shape="10.00,-1.60 100.00,-1.60"/>
  </edge>
  <edge id=":C_0" function="internal">
    <lane id=":C_0_0" index="0" width="3.20" shape="10.00,4.80 0.00,4.80"/>
  </edge>
  <junction id="C" type="traffic_light" shape="0.00,-6.40 10.00,-6.40 10.00,6.40 0.00,6.40"/>
  <junction id=":C_x" type="internal"/>
</net>
"""


@pytest.fixture(scope="module")
def ground(tmp_path_factory):
    path = tmp_path_factory.mktemp("net") / "scene.net.xml"
    path.write_text(NET)
    return ground_map(path, cell_m=0.05, margin_m=5.0)


def at(ground, x, y):
    return int(ground.material_at(np.array([[x, y]]))[0])


def test_lanes_and_junctions_are_asphalt_the_rest_off_road(ground):
    assert at(ground, 50.0, 3.0) == ASPHALT and at(ground, 50.0, -3.0) == ASPHALT
    assert at(ground, 5.0, 0.5) == ASPHALT                   # inside the junction polygon
    assert at(ground, 50.0, 8.0) == OFF_ROAD and at(ground, 50.0, -8.0) == OFF_ROAD
    assert at(ground, 500.0, 0.0) == OFF_ROAD                # off the map


def test_road_edges_and_the_centre_line_are_solid(ground):
    xs = np.linspace(12.0, 98.0, 200)
    for y in (6.4, -6.4, 0.0):   # the outer edges, and the line between the directions
        assert (ground.material_at(np.stack([xs, np.full_like(xs, y)], 1)) == MARKING).all(), y


def test_the_line_between_lanes_of_one_direction_is_dashed(ground):
    xs = np.arange(10.0, 100.0, 0.05) + 0.025
    painted = ground.material_at(np.stack([xs, np.full_like(xs, 3.2)], 1)) == MARKING
    assert painted.mean() == pytest.approx(DASH_M / DASH_PERIOD_M, abs=0.03)
    assert not painted.all() and painted.any()


def test_junction_lanes_carry_no_markings(ground):
    assert at(ground, 5.0, 6.4) != MARKING and at(ground, 5.0, 3.2) != MARKING
