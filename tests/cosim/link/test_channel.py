"""The channel model: timing on the medium, loss statistics, collisions and capture,
physics, common random numbers, and the ``channel:`` section of the scenario files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from hypothesis import given, settings, strategies as st

from cosim.link import channel as ch
from cosim.link.channel import (Bernoulli, Channel, Fate, GilbertElliott, Latency, Link, NoLoss,
                                Offer, OnAir, Physical)
from cosim.link.medium import Medium, backoff_slots
from cosim.link.propagation import Scene, link_condition
from cosim.core.config import ChannelConfig, load_scenario, parse_override, to_dict
from cosim.core.errors import ConfigError

ORIGIN = np.array([0.0, 0.0, 1.9])
NO_DELAY = Latency(0.0, 0.0)
# back to back, no access delay, no collisions; a 30 B header, for sums by hand
SCHEDULED = Medium(access="scheduled", header_bits=240.0)


def offer(sender: int, bits, x: float = 50.0) -> Offer:
    return Offer(sender, np.array([x, 0.0, 1.9]), np.asarray(bits, dtype=np.int64))


def send(chan: Channel, offers, frame: int = 0, scene=None, capture_s: float = 0.0):
    return chan.transmit(frame=frame, capture_s=capture_s, receiver=0,
                         receiver_position_m=ORIGIN, offers=offers, scene=scene).outcomes


# ---------------------------------------------------------------- medium


def test_airtime_and_queueing_by_hand():
    """Two senders, 6 Mbps, scheduled and interleaved: A0, B0, A1 in turn, each after the
    one before. A 1,000 B fragment + 30 B MAC header is 16 + 8,240 + 6 bits: 173 symbols;
    500 B is 4,262 bits: 89 symbols."""
    a = 40e-6 + 173 * 8e-6                  # 1.424 ms
    b = 40e-6 + 89 * 8e-6                   # 0.752 ms
    chan = Channel(seed=1, medium=Medium(6e6, header_bits=240.0, access="scheduled",
                                         order="sender_id"),
                   latency=NO_DELAY, deadline_s=10.0)
    out_a, out_b = send(chan, [offer(1, [8000, 8000]), offer(2, [4000])])
    prop = 50.0 / ch.SPEED_OF_LIGHT_MPS
    np.testing.assert_allclose(out_a.arrival_s, [a + prop, a + b + a + prop], rtol=0, atol=1e-12)
    np.testing.assert_allclose(out_b.arrival_s, [a + b + prop], rtol=0, atol=1e-12)
    # sequential turns: all of A, then B
    seq = Channel(seed=1, medium=Medium(6e6, header_bits=240.0, access="scheduled",
                                        scheduling="sequential", order="sender_id"),
                  latency=NO_DELAY, deadline_s=10.0)
    out_a, out_b = send(seq, [offer(1, [8000, 8000]), offer(2, [4000])])
    np.testing.assert_allclose(out_b.arrival_s, [2 * a + b + prop], rtol=0, atol=1e-12)


def test_round_robin_rotates_who_goes_first():
    medium = Medium(order="round_robin")
    assert [medium.turn_order([7, 3, 5], f) for f in range(3)] == [[1, 2, 0], [2, 0, 1],
                                                                   [0, 1, 2]]


def test_fragments_past_the_deadline_are_late():
    # 50 fp32 fragments of 1,124 B at 6 Mbps: 193 symbols, 1.584 ms each; 20 ms fixed
    each = 40e-6 + 193 * 8e-6
    room = 0.1 - 0.020 - 50 / ch.SPEED_OF_LIGHT_MPS        # 80 ms of air before the deadline
    chan = Channel(seed=0, medium=SCHEDULED, latency=Latency(0.020, 0.0), deadline_s=0.1)
    (alone,) = send(chan, [offer(1, [1124 * 8] * 50)])
    assert 50 * each < room and (alone.fate == Fate.DELIVERED).all()
    two = send(chan, [offer(1, [1124 * 8] * 50), offer(2, [1124 * 8] * 50)])
    on_time = int(room // each)                            # 50 of the 100 interleaved
    late = np.concatenate([o.fate for o in two]) == Fate.LATE
    assert late.sum() == 100 - on_time
    # interleaved turns share the loss of air fairly: each sender keeps its first 25
    assert [int((o.fate == Fate.DELIVERED).sum()) for o in two] == [25, 25]
    assert (two[0].fate[:25] == Fate.DELIVERED).all()


def test_load_grows_queueing():
    chan = Channel(seed=0, latency=NO_DELAY, deadline_s=10.0)
    alone = send(chan, [offer(1, [8000] * 10)])[0].arrival_s[-1]
    shared = send(chan, [offer(1, [8000] * 10), offer(2, [8000] * 10)])[0].arrival_s[-1]
    assert shared > alone


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.lists(st.integers(0, 12_000), min_size=1, max_size=8), min_size=1,
                      max_size=4),
       growth=st.data(),
       access=st.sampled_from([("edca", "interleave"), ("scheduled", "interleave"),
                               ("scheduled", "sequential")]),
       frame=st.integers(0, 10))
def test_delay_never_falls_as_payload_grows(sizes, growth, access, frame):
    # every message handed over at capture: with the jitter spent before the medium, a
    # longer frame can hold the air into another sender's hand-over and change who
    # contends with whom
    chan = Channel(seed=3, medium=Medium(access=access[0], scheduling=access[1]),
                   latency=Latency(0.01, 0.005, "receiver"), deadline_s=10.0)
    bigger = [[b + growth.draw(st.integers(0, 5000)) for b in bits] for bits in sizes]
    base = send(chan, [offer(i, bits) for i, bits in enumerate(sizes)], frame)
    grown = send(chan, [offer(i, bits) for i, bits in enumerate(bigger)], frame)
    for small, large in zip(base, grown):
        # who collides on EDCA is the backoffs' doing, not the frames' lengths
        lost = np.isnan(small.arrival_s)
        assert np.isnan(large.arrival_s).tolist() == lost.tolist()
        assert (large.arrival_s[~lost] >= small.arrival_s[~lost]).all()


# ---------------------------------------------------------------- loss statistics

N = 100_000


def one_long_frame(loss) -> np.ndarray:
    chan = Channel(seed=2024, loss=loss, latency=NO_DELAY, deadline_s=1e9)
    (out,) = send(chan, [offer(1, np.full(N, 8000))])
    return out.fate == Fate.LOST


def bursts(lost: np.ndarray) -> np.ndarray:
    edges = np.diff(np.concatenate([[0], lost.astype(np.int8), [0]]))
    return np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)


def test_bernoulli_loss_rate_within_sampling_error():
    p = 0.1
    lost = one_long_frame(Bernoulli(p))
    assert abs(lost.mean() - p) < 4 * math.sqrt(p * (1 - p) / N)
    # independent: burst lengths are geometric with mean 1 / (1 - p)
    runs = bursts(lost)
    assert abs(runs.mean() - 1 / (1 - p)) < 4 * math.sqrt(p) / (1 - p) / math.sqrt(len(runs))


def test_gilbert_elliott_loss_rate_and_burst_length():
    ge = GilbertElliott.from_loss(0.10, 4.0)
    assert ge.p == pytest.approx(0.25 * 0.1 / 0.9) and ge.r == 0.25  # p = 0.0278: 10 % loss, bursts of 4
    lost = one_long_frame(ge)
    loss, rho = 0.1, 1 - ge.p - ge.r          # lag-1 correlation of the state chain
    sd = math.sqrt(loss * (1 - loss) / N * (1 + rho) / (1 - rho))
    assert abs(lost.mean() - loss) < 4 * sd
    runs = bursts(lost)
    assert abs(runs.mean() - 4.0) < 4 * math.sqrt(1 - ge.r) / ge.r / math.sqrt(len(runs))
    # and the good runs between bursts have mean 1 / p
    gaps = bursts(~lost)
    assert abs(gaps.mean() - 1 / ge.p) < 4 * math.sqrt(1 - ge.p) / ge.p / math.sqrt(len(gaps))


def test_no_loss_loses_nothing():
    assert not one_long_frame(NoLoss())[:1000].any()


# ---------------------------------------------------------------- common random numbers


@pytest.mark.parametrize("loss", [Bernoulli(0.3), GilbertElliott.from_loss(0.3, 3.0)])
def test_same_pattern_for_same_count_and_a_prefix_for_fewer(loss):
    """The link errors' draws; the scheduled medium keeps collisions out of the picture
    (on EDCA a sender's collisions do depend on the others, as contention does)."""
    chan = Channel(seed=9, medium=SCHEDULED, loss=loss, latency=NO_DELAY, deadline_s=10.0)
    big = send(chan, [offer(1, [9000] * 40), offer(2, [9000] * 40)], frame=5)
    small = send(chan, [offer(1, [2000] * 40), offer(2, [500] * 12)], frame=5)
    assert (big[0].fate == Fate.LOST).tolist() == (small[0].fate == Fate.LOST).tolist()
    assert (big[1].fate == Fate.LOST)[:12].tolist() == (small[1].fate == Fate.LOST).tolist()
    # another frame, sender or seed is another realisation
    other = send(chan, [offer(1, [9000] * 40)], frame=6)[0].fate
    assert other.tolist() != big[0].fate.tolist()
    alone = send(chan, [offer(1, [9000] * 40)], frame=5)[0].fate  # other senders do not matter
    assert (alone == Fate.LOST).tolist() == (big[0].fate == Fate.LOST).tolist()


# ---------------------------------------------------------------- collisions and capture


def colliding_frame(seed: int, a: int, b: int) -> int:
    """The first frame in which senders a and b draw the same first backoff (AC_BE)."""
    return next(f for f in range(1000)
                if backoff_slots(seed, f, a, 1, 15)[0] == backoff_slots(seed, f, b, 1, 15)[0])


@pytest.mark.parametrize("loss", [NoLoss(), Bernoulli(0.0), Physical(shadowing=False)])
def test_two_senders_whose_backoffs_collide_lose_both_frames(loss):
    """Equal power from 50 m either side: SINR ~ 0 dB, and a 1,398 B frame needs 7 dB;
    the models without a power budget lose every frame of a collision."""
    frame = colliding_frame(13, 1, 2)
    chan = Channel(seed=13, loss=loss, latency=NO_DELAY, deadline_s=1.0)
    one, two = send(chan, [offer(1, [1398 * 8]), offer(2, [1398 * 8], x=-50.0)], frame=frame)
    assert one.collided.tolist() == two.collided.tolist() == [True]
    assert one.fate.tolist() == two.fate.tolist() == [Fate.LOST]
    assert one.error_rate == pytest.approx(1.0) and two.error_rate == pytest.approx(1.0)
    # the same frames a frame later, with backoffs that differ, both arrive
    later = next(f for f in range(frame + 1, 1000)
                 if backoff_slots(13, f, 1, 1, 15)[0] != backoff_slots(13, f, 2, 1, 15)[0])
    for out in send(chan, [offer(1, [1398 * 8]), offer(2, [1398 * 8], x=-50.0)], frame=later):
        assert out.fate.tolist() == [Fate.DELIVERED] and out.collided.tolist() == [False]


def test_the_stronger_frame_of_a_collision_can_survive_capture():
    """10 m against 300 m (urban LOS): the near frame's SINR is 24.7 dB over the far
    one's power, the far frame's -24.7 dB: the near one is decoded, the far one lost."""
    frame = colliding_frame(13, 1, 2)
    phy = Physical(shadowing=False)
    chan = Channel(seed=13, loss=phy, latency=NO_DELAY, deadline_s=1.0)
    near, far = send(chan, [offer(1, [1398 * 8], x=10.0), offer(2, [1398 * 8], x=300.0)],
                     frame=frame)
    assert near.collided.tolist() == far.collided.tolist() == [True]
    assert near.fate.tolist() == [Fate.DELIVERED] and far.fate.tolist() == [Fate.LOST]
    gap = phy.rx_power_dbm(near.link) - phy.rx_power_dbm(far.link)
    assert gap == pytest.approx(16.7 * math.log10(30.0))
    assert near.error_rate < 1e-9 and far.error_rate == pytest.approx(1.0)


def test_interference_enters_the_sinr_as_added_power():
    phy = Physical(shadowing=False)
    lk = Link(100.0, "LOS", 1.9, 1.9, 0.0, 0.0, 0.0)
    noise_mw = 10 ** (-95 / 10)
    assert float(phy.sinr_db(lk, np.array([0.0]))[0]) == pytest.approx(phy.snr_db(lk))
    # an interferer as strong as the noise halves the SINR: -3.01 dB
    assert float(phy.sinr_db(lk, np.array([noise_mw]))[0]) == pytest.approx(
        phy.snr_db(lk) - 10 * math.log10(2))


def test_duplicate_senders_are_refused():
    with pytest.raises(ValueError):
        send(Channel(seed=0), [offer(1, [10]), offer(1, [10])])


# ---------------------------------------------------------------- physics


def link(d: float, condition="LOS", blocker=0.0, shadow=0.0, block=0.0) -> Link:
    return Link(d, condition, 1.9, 1.9, blocker, shadow, block)


def per(model: Physical, link: Link, payload_bytes: int = 1398, rate_bps: float = 6e6) -> float:
    """One fragment's PER on ``link``, alone on the air."""
    air = OnAir(np.array([payload_bytes * 8 + 240.0]), rate_bps, np.zeros(1))
    return float(model.error_rates(link, air)[0])


def test_per_rises_with_distance():
    phy = Physical(shadowing=False)
    for condition in ("LOS", "NLOSv", "NLOS"):
        pers = [per(phy, link(d, condition, blocker=3.0)) for d in np.linspace(5, 1500, 300)]
        assert (np.diff(pers) >= 0).all()
        assert pers[-1] > pers[0]


def test_per_rises_with_blockage():
    phy = Physical(shadowing=False)
    for d in (30.0, 70.0, 150.0, 300.0):
        los = per(phy, link(d))
        car = per(phy, link(d, "NLOSv", blocker=1.6))   # antennas above a car: 0 dB
        truck = per(phy, link(d, "NLOSv", blocker=3.0))
        building = per(phy, link(d, "NLOS"))
        assert los == car <= truck <= building
    # 300 m at 27 Mbps (64-QAM 3/4): LOS 23.8 dB in the waterfall, a truck's 9 dB beyond it
    assert per(phy, link(300.0, "NLOSv", 3.0), rate_bps=27e6) > 10 * per(phy, link(300.0),
                                                                          rate_bps=27e6) > 0
    # 70 m urban: LOS at 33.7 dB loses nothing; behind a building 11.2 dB is 4 dB above
    # the waterfall, and a fade of one shadowing sigma (4 dB) puts it there
    assert per(phy, link(70.0)) < per(phy, link(70.0, "NLOS")) < 1e-9
    assert 0.01 < per(Physical(), link(70.0, "NLOS", shadow=1.0)) < 0.5


def box(x, y, z, l, w, h, yaw=0.0):
    return np.array([[x, y, z, l, w, h, yaw]], dtype=float)


def test_scene_geometry_decides_the_link_condition():
    tx, rx = np.array([60.0, 0.0, 1.9]), ORIGIN
    truck = box(30, 0, 1.5, 8, 2.5, 3.0)
    building = box(30, 0, 7.5, 20, 20, 15)
    car = box(30, 0, 0.75, 4.5, 1.8, 1.5)
    empty = np.zeros((0, 7))
    assert link_condition(tx, rx, Scene(empty, truck)) == ("NLOSv", 3.0)
    assert link_condition(tx, rx, Scene(building, truck))[0] == "NLOS"
    assert link_condition(tx, rx, Scene(empty, truck), exclude=[0]) == ("LOS", 0.0)
    phy = Physical(shadowing=False)
    chan = Channel(seed=0, loss=phy, latency=NO_DELAY, deadline_s=1.0)
    links = {name: chan.transmit(frame=0, capture_s=0.0, receiver=0, receiver_position_m=rx,
                                 offers=[Offer(1, tx, np.array([8000]))],
                                 scene=Scene(b, v)).outcomes[0].link
             for name, b, v in (("los", empty, car), ("truck", empty, truck),
                                ("building", building, empty))}
    assert [links[n].condition for n in ("los", "truck", "building")] == ["LOS", "NLOSv", "NLOS"]
    snr = {name: phy.snr_db(lk) for name, lk in links.items()}
    assert snr["los"] > snr["truck"] > snr["building"]


def test_without_geometry_the_los_probability_decides():
    chan = Channel(seed=4, loss=Physical(), latency=NO_DELAY, use_geometry=False)
    near = [send(chan, [offer(1, [10], x=5.0)], frame=f)[0].link.condition for f in range(200)]
    far = [send(chan, [offer(1, [10], x=300.0)], frame=f)[0].link.condition for f in range(200)]
    assert near.count("LOS") > 180 and far.count("LOS") < 20   # 1.05 e^-0.057, e^-3.42


def test_jitter_mean_is_the_configured_mean():
    chan = Channel(seed=5, medium=SCHEDULED, latency=Latency(0.01, 0.02), deadline_s=10.0)
    delays = [send(chan, [offer(1, [0], x=0.0)], frame=f)[0].arrival_s[0] for f in range(4000)]
    excess = np.array(delays) - 0.01 - float(SCHEDULED.airtime_s(0.0))
    assert excess.min() >= 0
    assert abs(excess.mean() - 0.02) < 4 * 0.02 / math.sqrt(2) / math.sqrt(4000)


# ---------------------------------------------------------------- config


def test_intersection_names_the_defaults():
    scenario = load_scenario("scenarios/intersection.yaml")
    # equal up to decimal parsing ("40us" is 3.9999999999999996e-05 s)
    got, want = flat(scenario.channel), flat(ChannelConfig())
    assert want["physical.environment"] == "auto" and got["physical.environment"] == "urban"
    want["physical.environment"] = "urban"                # stated, as every scenario does
    assert got.keys() == want.keys()
    for key, value in want.items():
        assert got[key] == (pytest.approx(value, rel=1e-12) if isinstance(value, float)
                            else value), key
    assert scenario.channel.medium.rate_bps == 6e6 and scenario.channel.deadline_s == 0.1
    assert scenario.channel.codec.mtu_bytes == 1398
    built = ch.build_channel(scenario.channel, scenario.seed, scenario.channel_environment)
    assert isinstance(built.loss, Physical)
    assert built.medium.access == "edca" and built.medium.aifs_s == pytest.approx(110e-6)
    assert built.medium.header_bits == 169 * 8 == scenario.channel.stack.total_bits
    assert built.loss.environment == built.environment == "urban"


@pytest.mark.parametrize("path, environment", [
    ("scenarios/intersection.yaml", "urban"), ("scenarios/urban_grid.yaml", "urban"),
    ("scenarios/highway.yaml", "highway")])
def test_each_scenario_states_its_channel_environment(path, environment):
    scenario = load_scenario(path)
    assert scenario.channel.physical.environment == environment == scenario.channel_environment
    built = ch.build_channel(scenario.channel, 0, scenario.channel_environment)
    assert built.loss.environment == built.environment == environment


def test_an_unstated_environment_follows_the_network():
    highway = load_scenario("scenarios/highway.yaml", {"channel.physical.environment": "auto"})
    assert highway.channel_environment == "highway"
    city = load_scenario("scenarios/intersection.yaml", {"channel.physical.environment": "auto"})
    assert city.channel_environment == "urban"


def flat(cfg) -> dict:
    out = {}

    def walk(node, prefix):
        for key, value in node.items():
            if isinstance(value, dict):
                walk(value, f"{prefix}{key}.")
            else:
                out[prefix + key] = value
    walk(to_dict(cfg), "")
    return out


def overridden(*pairs: str) -> ChannelConfig:
    return load_scenario("scenarios/intersection.yaml",
                         dict(parse_override(p) for p in pairs)).channel


def test_overrides_select_each_loss_model():
    ge = overridden("channel.loss.model=gilbert_elliott", "channel.loss.probability=0.1",
                    "channel.loss.burst_length=4")
    model = ch.build_channel(ge, 0, "urban").loss
    assert isinstance(model, GilbertElliott) and model.r == 0.25
    explicit = overridden("channel.loss.model=gilbert_elliott", "channel.loss.p_good_bad=0.05",
                          "channel.loss.p_bad_good=0.5")
    assert ch.build_channel(explicit, 0, "urban").loss == GilbertElliott(0.05, 0.5)
    bern = overridden("channel.loss.model=bernoulli", "channel.loss.probability=0.2")
    assert ch.build_channel(bern, 0, "urban").loss == Bernoulli(0.2)
    fast = overridden("channel.medium.rate=27Mbps", "channel.latency.fixed=2ms")
    assert fast.medium.rate_bps == 27e6 and fast.latency.fixed_s == pytest.approx(0.002)


@pytest.mark.parametrize("pair, path", [
    ("channel.medium.rate=5Mbps", "channel.medium.rate"),
    ("channel.medium.rate=6", "channel.medium.rate"),
    ("channel.medium.rate=30Mbps", "channel.medium.rate"),
    ("channel.loss.model=rayleigh", "channel.loss.model"),
    ("channel.loss.probability=1.5", "channel.loss.probability"),
    ("channel.loss.p_good_bad=0.1", "channel.loss.p_good_bad"),
    ("channel.deadline=0s", "channel.deadline"),
    ("channel.latency.fixed=-1ms", "channel.latency.fixed"),
    ("channel.physical.tx_power=23dB", "channel.physical.tx_power"),
    ("channel.codec.precisions=[fp8]", "channel.codec.precisions[0]"),
    ("channel.codec.precisions=[]", "channel.codec.precisions"),
    ("channel.codec.layout=zip", "channel.codec.layout"),
    ("channel.medium.rates=6Mbps", "channel.medium.rates"),
    ("channel.medium.access=tdma", "channel.medium.access"),
    ("channel.medium.access_category=AC_XX", "channel.medium.access_category"),
    ("channel.physical.environment=rural", "channel.physical.environment"),
])
def test_bad_channel_values_name_their_key(pair, path):
    with pytest.raises(ConfigError) as info:
        overridden(pair)
    assert info.value.path == path


def test_gilbert_elliott_needs_a_reachable_mean_loss():
    with pytest.raises(ConfigError) as info:
        overridden("channel.loss.model=gilbert_elliott", "channel.loss.probability=0.9",
                   "channel.loss.burst_length=2")
    assert info.value.path == "channel.loss.burst_length"


def test_shadowing_follows_the_vehicles_not_the_frame():
    chan = Channel(seed=3, loss=Physical(), latency=NO_DELAY)
    same = {send(chan, [offer(1, [10])], frame=f)[0].link.shadow_z for f in range(5)}
    assert len(same) == 1                                   # parked: one fade every frame
    far = send(chan, [offer(1, [10], x=150.0)], frame=0)[0].link.shadow_z
    assert far not in same


# ---------------------------------------------------------------- the deadline, capture time


@pytest.mark.parametrize("capture_s", [0.0, 41.5, 3600.25])
def test_the_deadline_counts_from_the_frames_capture_time(capture_s):
    """40 fragments of 1,000 B at 6 Mbps, 20 ms fixed latency, 50 ms deadline: the first
    21 land within 30 ms of air after the stack delay, whenever the frame was captured."""
    each = 40e-6 + 173 * 8e-6                             # 1.424 ms per fragment
    prop = 50.0 / ch.SPEED_OF_LIGHT_MPS
    chan = Channel(seed=0, medium=SCHEDULED, latency=Latency(0.020, 0.0), deadline_s=0.05)
    (out,) = send(chan, [offer(1, [8000] * 40)], capture_s=capture_s)
    np.testing.assert_allclose(out.arrival_s, capture_s + 0.020 + prop + each * np.arange(1, 41),
                               rtol=0, atol=1e-9)
    on_time = int((0.05 - 0.020 - prop) // each)
    assert on_time == 21                                  # 29.90 ms of air in, 31.33 ms out
    assert out.fate.tolist() == [Fate.DELIVERED] * on_time + [Fate.LATE] * (40 - on_time)


def test_a_later_capture_shifts_every_arrival_and_changes_no_fate():
    """Jitter, loss and two senders: the same frame captured 97.3 s later keeps every
    fate and every delay; only the clock moves."""
    chan = Channel(seed=11, loss=Bernoulli(0.2), latency=Latency(0.010, 0.005), deadline_s=0.03)
    offers = [offer(1, [9000] * 12), offer(2, [6000] * 9, x=80.0)]
    at_zero = send(chan, offers, frame=3)
    later = send(chan, offers, frame=3, capture_s=97.3)
    for a, b in zip(at_zero, later):
        assert b.fate.tolist() == a.fate.tolist()
        np.testing.assert_allclose(b.arrival_s - 97.3, a.arrival_s, rtol=0, atol=1e-9)
    fates = set(np.concatenate([o.fate for o in at_zero]).tolist())
    assert fates == {Fate.DELIVERED, Fate.LOST, Fate.LATE}   # the case exercises all three


def test_a_fragment_both_lost_and_late_counts_once_as_lost():
    """A lost fragment never arrives (its arrival time is NaN), so it cannot be late:
    where the loss draw and the deadline both strike, the fate is LOST, and every
    fragment has exactly one fate. The loss draws do not depend on the deadline (common
    random numbers), so a loss-free channel says who is late and a deadline-free one
    who is lost."""
    fragments = [offer(1, [8000] * 60)]
    same = dict(seed=21, latency=Latency(0.020, 0.0))
    timing = send(Channel(loss=NoLoss(), deadline_s=0.05, **same), fragments, capture_s=7.0)[0]
    drops = send(Channel(loss=Bernoulli(0.3), deadline_s=1e3, **same), fragments, capture_s=7.0)[0]
    (both,) = send(Channel(loss=Bernoulli(0.3), deadline_s=0.05, **same), fragments, capture_s=7.0)
    late, lost = timing.fate == Fate.LATE, drops.fate == Fate.LOST
    assert (late & lost).any() and (late & ~lost).any() and (lost & ~late).any()
    expected = np.where(lost, Fate.LOST, np.where(late, Fate.LATE, Fate.DELIVERED))
    assert both.fate.tolist() == expected.tolist()
    assert np.isnan(both.arrival_s[lost]).all() and not np.isnan(both.arrival_s[~lost]).any()
    counts = {fate: int((both.fate == fate).sum()) for fate in Fate}
    assert sum(counts.values()) == 60
    assert counts[Fate.LOST] == lost.sum() and counts[Fate.LATE] == (late & ~lost).sum()


def test_jitter_spent_before_the_medium_desynchronises_senders_and_keeps_a_lone_delay():
    """Six senders of one 300 B frame each, captured together: handed over at capture,
    they all count their backoffs from the same instant and often end in one slot; handed
    over after their own stack delay, most find the medium idle and go alone. A lone
    sender's arrival is the same either way: the same delay, spent on the other side."""
    def channel(side):
        return Channel(seed=6, medium=Medium(), latency=Latency(0.01, 0.005, side),
                       deadline_s=1.0)
    together, apart = channel("receiver"), channel("sender")
    offers = [offer(i, [2400], x=10.0 + i) for i in range(6)]
    hits = {name: sum(int(o.collided.sum()) for f in range(300) for o in send(c, offers, f))
            for name, c in (("together", together), ("apart", apart))}
    assert hits["apart"] < 0.5 * hits["together"]
    for f in range(20):
        (a,) = send(together, [offer(1, [2400, 8000])], f)
        (b,) = send(apart, [offer(1, [2400, 8000])], f)
        np.testing.assert_allclose(a.arrival_s, b.arrival_s, rtol=0, atol=1e-12)
