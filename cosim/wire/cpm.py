"""Collective Perception Messages (ETSI TS 103 324 v2.1.1), UPER, as a sender's boxes.

A CPM holds an ITS PDU header (protocol version 2, message id 14, the station id), a
management container (reference time and the sender's reference position), and three
wrapped containers: the originating vehicle container (the sender's heading), the sensor
information container (one LiDAR: a radial perception region of its range and field of
view and elevations) and the perceived object container (one perceived object per box). The ASN.1 is
``cpm.asn`` beside this module, the standard's own type assignments; ``asn1tools``
compiles it once per process.

What a box becomes, and the standard's quantisation that the ego then sees:

* position: the box centre in the sender's sensor frame (x forward, y left, z up),
  relative to the reference position (the sensor), in 0.01 m;
* yaw: ``angles.zAngle`` in 0.1 deg in [0, 360) of the same frame;
* size: ``objectDimensionX/Y/Z`` = length, width, height in 0.1 m (at most 25.5 m);
* the sensor: a radial perception region of the LiDAR's range, all round, between its
  lowest and highest beam elevations;
* class: a vehicle of unknown subclass (the detector has one class, vehicle), whose
  classification confidence (percent, 1-100) carries the detector's score;
* every value is rounded up to its step, as the standard defines each step ("n if the
  value is at most n steps and more than n - 1"), and clipped to its range.

Reference position: the sensor's world x, y as WGS84 latitude and longitude (0.1
micro-degree) on a local tangent plane at ``ORIGIN_DEG``, and its height as altitude
(0.01 m); the heading (0.1 deg, clockwise from north) from its yaw. Reference time:
TimestampIts of the simulation time, time 0 being ``EPOCH_MS``, so a CPM is stamped as
the ETSI clock would stamp it.

Segmentation (the management container's ``segmentationInfo``): where one CPM of all the
boxes would not fit ``max_bytes``, :func:`segment_cpm` splits the boxes, best scores
first, over at most 8 CPMs, each a whole CPM with its share of the objects, so each
segment is read alone; what 8 segments cannot carry is left out, lowest scores first.

Anything ``decode_cpm`` cannot read as such a CPM raises :class:`PacketError`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim.core.errors import PacketError
from cosim.wire.checks import check_value
from cosim.wire.format import (CHECK, CHECK_BYTES, CPM_HEADER, CPM_HEADER_BYTES,
                               CPM_OVERHEAD_BYTES, MAGIC, T_CPM, VERSION)

ASN1 = Path(__file__).with_name("cpm.asn")
PROTOCOL_VERSION = 2
MESSAGE_ID = 14                   # cpm (MessageId of the CDD)
MAX_OBJECTS = 255                 # numberOfPerceivedObjects: CardinalNumber1B
MAX_SEGMENTS = 8                  # MessageSegmentationInfo: totalMsgNo 1..8
EARTH_RADIUS_M = 6_378_137.0      # WGS84 semi-major axis
ORIGIN_DEG = (48.1374, 11.5755)   # where a scenario's world origin lies (lat, lon)
# Simulation time 0 as TimestampIts: 2026-01-01 00:00 UTC, in the TAI milliseconds since
# 2004-01-01 00:00 UTC that TimestampIts counts (the 8,036 days between, and the 5 leap
# seconds inserted since 2004).
EPOCH_MS = 8_036 * 86_400_000 + 5_000
VEHICLE_UNKNOWN = 0               # TrafficParticipantType unknown
LIDAR = 2                         # SensorType lidar


@dataclass(frozen=True)
class Cpm:
    """What a decoded CPM tells the ego: who sent it, when, from where, and its boxes
    (n, 7) in the sender's sensor frame with their scores (n,), as quantised."""

    station_id: int
    time_s: float
    pose: np.ndarray        # (4, 4) sender sensor -> world, from the reference position
    boxes: np.ndarray       # (n, 7) x, y, z, l, w, h, yaw
    scores: np.ndarray      # (n,)
    object_ids: np.ndarray  # (n,) each box's rank in the sender's message
    segment: tuple[int, int] | None = None   # (this, total) when segmented


@functools.cache
def _spec():
    import asn1tools

    return asn1tools.compile_files(str(ASN1), "uper")


def _up(value: np.ndarray | float, step: float, lo: int, hi: int) -> np.ndarray:
    """``value`` in steps of ``step``, rounded up as the standard's steps are, clipped."""
    return np.clip(np.ceil(np.round(np.asarray(value, float) / step, 9)), lo, hi).astype(int)


def _geodetic(x: float, y: float) -> tuple[int, int]:
    lat0, lon0 = ORIGIN_DEG
    lat = lat0 + math.degrees(y / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(x / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return round(lat * 1e7), round(lon * 1e7)


def _local(lat: int, lon: int) -> tuple[float, float]:
    lat0, lon0 = ORIGIN_DEG
    y = math.radians(lat / 1e7 - lat0) * EARTH_RADIUS_M
    x = math.radians(lon / 1e7 - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
    return x, y


def encode_cpm(station_id: int, time_s: float, pose: np.ndarray, boxes: np.ndarray,
               scores: np.ndarray, *, sensor_range_m: float = 120.0,
               vertical_fov_deg: tuple[float, float] = (-25.0, 15.0),
               segment: tuple[int, int] | None = None, first_id: int = 0) -> bytes:
    """One CPM (UPER bytes) of ``boxes`` (n <= 255, sender frame) with ``scores``; the
    objects' ids count from ``first_id`` (a segment's first box's rank in the message).
    The sensor's region: ``sensor_range_m`` all round, between the elevations
    ``vertical_fov_deg`` (lowest, highest)."""
    boxes, scores = np.asarray(boxes, float).reshape(-1, 7), np.asarray(scores, float)
    if len(boxes) > MAX_OBJECTS or len(scores) != len(boxes):
        raise ValueError(f"a CPM carries at most {MAX_OBJECTS} objects, one score each; got "
                         f"{len(boxes)} boxes and {len(scores)} scores")
    pose = np.asarray(pose, float)
    lat, lon = _geodetic(pose[0, 3], pose[1, 3])
    yaw_deg = math.degrees(math.atan2(pose[1, 0], pose[0, 0]))
    heading = int(_up((90.0 - yaw_deg) % 360.0, 0.1, 0, 3599)) % 3600
    management = {"referenceTime": EPOCH_MS + round(time_s * 1000),
                  "referencePosition": {
                      "latitude": lat, "longitude": lon,
                      "positionConfidenceEllipse": {"semiMajorConfidence": 4095,
                                                    "semiMinorConfidence": 4095,
                                                    "semiMajorOrientation": 3601},
                      "altitude": {"altitudeValue": int(_up(pose[2, 3], 0.01, -100000, 800000)),
                                   "altitudeConfidence": "unavailable"}}}
    if segment is not None:
        management["segmentationInfo"] = {"thisMsgNo": segment[0], "totalMsgNo": segment[1]}
    spec = _spec()
    vehicle = spec.encode("OriginatingVehicleContainer",
                          {"orientationAngle": {"value": heading, "confidence": 127}})
    sensor = spec.encode("SensorInformationContainer", [{
        "sensorId": 0, "sensorType": LIDAR, "shadowingApplies": True,
        "perceptionRegionShape": ("radial", {
            "range": int(_up(sensor_range_m, 0.1, 0, 4095)),
            "horizontalOpeningAngleStart": 0, "horizontalOpeningAngleEnd": 3599,
            "verticalOpeningAngleStart": int(_up(vertical_fov_deg[0] % 360.0, 0.1, 0, 3600)) % 3600,
            "verticalOpeningAngleEnd": int(_up(vertical_fov_deg[1] % 360.0, 0.1, 0, 3600)) % 3600})}])
    xyz = _up(boxes[:, :3], 0.01, -131072, 131071)
    size = _up(boxes[:, 3:6], 0.1, 1, 255)
    yaw = _up(np.degrees(boxes[:, 6]) % 360.0, 0.1, 0, 3600) % 3600
    level = _up(scores, 0.01, 1, 100)
    objects = [{
        "objectId": first_id + i, "measurementDeltaTime": 0,
        "position": {axis: {"value": int(xyz[i, j]), "confidence": 4096}
                     for j, axis in enumerate(("xCoordinate", "yCoordinate", "zCoordinate"))},
        "angles": {"zAngle": {"value": int(yaw[i]), "confidence": 127}},
        "objectDimensionX": {"value": int(size[i, 0]), "confidence": 32},
        "objectDimensionY": {"value": int(size[i, 1]), "confidence": 32},
        "objectDimensionZ": {"value": int(size[i, 2]), "confidence": 32},
        "classification": [{"objectClass": ("vehicleSubClass", VEHICLE_UNKNOWN),
                            "confidence": int(level[i])}],
    } for i in range(len(boxes))]
    perceived = spec.encode("PerceivedObjectContainer",
                            {"numberOfPerceivedObjects": len(objects), "perceivedObjects": objects})
    return spec.encode("CollectivePerceptionMessage", {
        "header": {"protocolVersion": PROTOCOL_VERSION, "messageId": MESSAGE_ID,
                   "stationId": int(station_id)},
        "payload": {"managementContainer": management,
                    "cpmContainers": [{"containerId": 1, "containerData": vehicle},
                                      {"containerId": 3, "containerData": sensor},
                                      {"containerId": 5, "containerData": perceived}]}})


def segment_cpm(station_id: int, time_s: float, pose: np.ndarray, boxes: np.ndarray,
                scores: np.ndarray, *, max_bytes: int, sensor_range_m: float = 120.0,
                vertical_fov_deg: tuple[float, float] = (-25.0, 15.0)) -> list[bytes]:
    """The CPM of ``boxes`` as segments of at most ``max_bytes`` each (one CPM when all
    fit): the boxes in score order, each segment as full as it can be, at most 8."""
    boxes, scores = np.asarray(boxes, float).reshape(-1, 7), np.asarray(scores, float)
    order = np.argsort(-scores, kind="stable")
    boxes, scores = boxes[order], scores[order]

    def cpm(lo: int, hi: int, segment=None) -> bytes:
        return encode_cpm(station_id, time_s, pose, boxes[lo:hi], scores[lo:hi],
                          sensor_range_m=sensor_range_m, vertical_fov_deg=vertical_fov_deg,
                          segment=segment, first_id=lo)

    if len(boxes) <= MAX_OBJECTS:
        whole = cpm(0, len(boxes))
        if len(whole) <= max_bytes:
            return [whole]
    if len(cpm(0, 0, (1, 1))) > max_bytes:
        raise ValueError(f"max_bytes {max_bytes} holds no CPM, not even one without objects")
    cuts, start = [0], 0
    while start < len(boxes) and len(cuts) <= MAX_SEGMENTS:
        lo, hi = start, min(len(boxes), start + MAX_OBJECTS)   # the most that fit, bisected
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if len(cpm(start, mid, (1, 1))) <= max_bytes else (lo, mid - 1)
        if lo == start:
            break
        start = lo
        cuts.append(start)
    total = len(cuts) - 1
    return [cpm(a, b, (i + 1, total)) for i, (a, b) in enumerate(zip(cuts, cuts[1:]))]


def cpm_packets(agent_id: int, frame: int, time_s: float, pose: np.ndarray, boxes: np.ndarray,
                scores: np.ndarray, *, message_id: int, mtu_bytes: int,
                sensor_range_m: float = 120.0,
                vertical_fov_deg: tuple[float, float] = (-25.0, 15.0)) -> list[bytes]:
    """The CPM of ``boxes`` as packets of at most ``mtu_bytes``: each segment framed as a
    type-5 record (:mod:`cosim.wire.format`), the station id the agent id."""
    segments = segment_cpm(agent_id, time_s, pose, boxes, scores,
                           max_bytes=mtu_bytes - CPM_OVERHEAD_BYTES, sensor_range_m=sensor_range_m,
                           vertical_fov_deg=vertical_fov_deg)
    out = []
    for segment in segments:
        head = CPM_HEADER.pack(MAGIC, VERSION << 4 | T_CPM, message_id & 0xFFFFFFFF,
                               agent_id & 0xFFFFFFFF, frame & 0xFFFFFFFF, len(segment))
        body = head + segment
        out.append(body + CHECK.pack(check_value(body)))
    return out


@functools.cache
def cpm_bytes(n: int, mtu_bytes: int) -> int:
    """Bytes of the packets of a CPM of ``n`` boxes (what :func:`cpm_packets` makes: UPER
    writes every field of these at a fixed width, so the values do not count)."""
    boxes = np.tile([1.0, 1.0, -1.0, 4.5, 1.8, 1.5, 0.0], (n, 1))
    return sum(map(len, cpm_packets(0, 0, 0.0, np.eye(4), boxes, np.linspace(1.0, 0.5, n),
                                    message_id=0, mtu_bytes=mtu_bytes)))


def fit_cpm(budget_bits: float, n_max: int, mtu_bytes: int) -> tuple[int, int]:
    """The most boxes (<= ``n_max``) whose CPM packets fit ``budget_bits``, and their bits
    ((0, 0) where not even an empty CPM fits)."""
    lo, hi = -1, n_max
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if 8 * cpm_bytes(mid, mtu_bytes) <= budget_bits else (lo, mid - 1)
    return (0, 0) if lo < 0 else (lo, 8 * cpm_bytes(lo, mtu_bytes))


@dataclass(frozen=True)
class CpmRecord:
    """One arrived CPM segment: its frame fields and the boxes it carries."""

    message_id: int
    agent_id: int
    frame: int
    cpm: Cpm


def read_cpm_packet(data: bytes) -> CpmRecord:
    """A type-5 record's header, check value and CPM; PacketError where any is wrong."""
    view = memoryview(data)
    size = len(view)
    if size < CPM_OVERHEAD_BYTES:
        raise PacketError(f"truncated: {size} B is shorter than a CPM segment's "
                          f"{CPM_OVERHEAD_BYTES} B of framing")
    magic, vt, mid, agent, frame, length = CPM_HEADER.unpack_from(view, 0)
    if magic != MAGIC or vt != (VERSION << 4 | T_CPM):
        raise PacketError(f"not a CPM segment (magic 0x{magic:02X}, version/type 0x{vt:02X})")
    if size != CPM_OVERHEAD_BYTES + length:
        raise PacketError(f"length {size} B does not match a CPM of {length} B")
    if check_value(view[:size - CHECK_BYTES]) != CHECK.unpack_from(view, size - CHECK_BYTES)[0]:
        raise PacketError("checksum mismatch")
    cpm = decode_cpm(bytes(view[CPM_HEADER_BYTES:size - CHECK_BYTES]))
    if cpm.station_id != agent:
        raise PacketError(f"CPM of station {cpm.station_id} framed as agent {agent}")
    return CpmRecord(mid, agent, frame, cpm)


def decode_cpm(data: bytes) -> Cpm:
    """The CPM of ``data``; PacketError where it is no CPM this module can read."""
    import asn1tools

    spec = _spec()
    try:
        cpm = spec.decode("CollectivePerceptionMessage", bytes(data))
        header, payload = cpm["header"], cpm["payload"]
        if header["protocolVersion"] != PROTOCOL_VERSION or header["messageId"] != MESSAGE_ID:
            raise PacketError(f"not a CPM v{PROTOCOL_VERSION}: protocol version "
                              f"{header['protocolVersion']}, message id {header['messageId']}")
        containers = {c["containerId"]: c["containerData"] for c in payload["cpmContainers"]}
        if 1 not in containers:
            raise PacketError("CPM without an originating vehicle container")
        vehicle = spec.decode("OriginatingVehicleContainer", containers[1])
        perceived = (spec.decode("PerceivedObjectContainer", containers[5]) if 5 in containers
                     else {"numberOfPerceivedObjects": 0, "perceivedObjects": []})
    except (asn1tools.Error, KeyError, TypeError, ValueError) as exc:
        raise PacketError(f"CPM: {type(exc).__name__}: {exc}") from None
    management = payload["managementContainer"]
    position = management["referencePosition"]
    objects = perceived["perceivedObjects"]
    if perceived["numberOfPerceivedObjects"] != len(objects):
        raise PacketError(f"CPM: numberOfPerceivedObjects {perceived['numberOfPerceivedObjects']} "
                          f"but {len(objects)} perceived objects")
    x, y = _local(position["latitude"], position["longitude"])
    heading = vehicle["orientationAngle"]["value"]
    if heading >= 3600:
        raise PacketError(f"CPM: orientation angle {heading} is no heading")
    yaw = math.radians(90.0 - heading / 10.0)
    pose = np.eye(4)
    pose[:3, :3] = [[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0],
                    [0.0, 0.0, 1.0]]
    pose[:3, 3] = [x, y, position["altitude"]["altitudeValue"] / 100.0]
    boxes, scores = np.zeros((len(objects), 7)), np.zeros(len(objects))
    ids = np.array([o.get("objectId", -1) for o in objects], dtype=np.int64)
    for i, o in enumerate(objects):
        try:
            p = o["position"]
            boxes[i, :3] = [p["xCoordinate"]["value"], p["yCoordinate"]["value"],
                            p.get("zCoordinate", {"value": 0})["value"]]
            boxes[i, 3:6] = [o["objectDimensionX"]["value"], o["objectDimensionY"]["value"],
                             o["objectDimensionZ"]["value"]]
            boxes[i, 6] = o["angles"]["zAngle"]["value"]
            scores[i] = o["classification"][0]["confidence"]
        except (KeyError, IndexError) as exc:
            raise PacketError(f"CPM: perceived object {i} lacks {exc}, which a box needs") from None
    if (boxes[:, 3:6] > 255).any() or (boxes[:, 6] >= 3600).any() or (scores > 100).any():
        raise PacketError("CPM: a perceived object's size, angle or confidence is 'unavailable'")
    boxes[:, :3] /= 100.0
    boxes[:, 3:6] /= 10.0
    boxes[:, 6] = np.radians(boxes[:, 6] / 10.0)
    segment = management.get("segmentationInfo")
    return Cpm(station_id=header["stationId"],
               time_s=(management["referenceTime"] - EPOCH_MS) / 1000.0, pose=pose,
               boxes=boxes, scores=scores / 100.0, object_ids=ids,
               segment=None if segment is None else (segment["thisMsgNo"], segment["totalMsgNo"]))
