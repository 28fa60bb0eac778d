"""Gas readings from a recorded ROS 2 bag (rosbag2: sqlite3 or MCAP), each paired with the robot's pose.

:func:`read` opens a bag with the pure-Python ``rosbags`` (the ``[ros]`` extra; no ROS installed), takes the
gas topic's messages — ``olfaction_msgs/msg/GasSensor`` (MAPIRlab's and GADEN's; its definition is registered
here, :data:`GAS_SENSOR_MSG`, for bags that do not carry it) or ``std_msgs/msg/Float64``/``Float32`` — and the pose
topic's — ``geometry_msgs/msg/PoseWithCovarianceStamped`` (AMCL's ``/amcl_pose``), ``nav_msgs/msg/Odometry`` or
``geometry_msgs/msg/PoseStamped`` — and gives each reading the position interpolated linearly between the two
poses around its stamp (the header's stamp where set, else the time the bag received it). A reading with no pose
on both sides within ``max_pose_gap`` seconds has no position: refused, or skipped and listed. The positions are in
the pose topic's frame (``map`` for AMCL); :mod:`gsljax.field.replay` moves them into its area.

``GasSensor``'s ``raw`` is taken in its ``raw_units`` (recorded); a MOX reading in ohms is converted to ppm as
MAPIRlab's GSL server does (``gsl_server`` ``Algorithm::ppmFromGasMsg``): ``(raw / 50 kΩ / calib_a) ^ (1 /
calib_b)``, so it needs ``calib_a`` and ``calib_b`` set. Temperature and humidity readings are refused.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

# olfaction_msgs/msg/GasSensor (MAPIRlab's olfaction_msgs for ROS 2): the sensor's kind and its reading.
GAS_SENSOR_MSG = """\
uint8 TECH_UNKNOWN = 0
uint8 TECH_MOX = 1
uint8 TECH_AEC = 2
uint8 TECH_EQ = 50
uint8 TECH_PID = 51
uint8 TECH_SAW = 52
uint8 TECH_TDLAS = 53
uint8 TECH_TEMP = 100
uint8 TECH_HUMIDITY = 101
uint8 TECH_NOT_VALID = 255
uint8 MANU_UNKNOWN = 0
uint8 MANU_FIGARO = 1
uint8 MANU_ALPHASENSE = 2
uint8 MANU_SGX = 3
uint8 MANU_RAE = 50
uint8 MANU_HANWEI = 51
uint8 MANU_NOT_VALID = 255
uint8 MPN_UNKNOWN = 0
uint8 MPN_TGS2620 = 50
uint8 MPN_TGS2600 = 51
uint8 MPN_TGS2611 = 52
uint8 MPN_TGS2610 = 53
uint8 MPN_TGS2612 = 54
uint8 MPN_MINIRAELITE = 70
uint8 MPN_NOT_VALID = 255
uint8 UNITS_UNKNOWN = 0
uint8 UNITS_VOLT = 1
uint8 UNITS_AMP = 2
uint8 UNITS_PPM = 3
uint8 UNITS_PPB = 4
uint8 UNITS_OHM = 5
uint8 UNITS_CENTIGRADE = 100
uint8 UNITS_RELATIVEHUMIDITY = 101
uint8 UNITS_NOT_VALID = 255
std_msgs/Header header
uint8 technology
uint8 manufacturer
uint8 mpn
float64 raw
uint8 raw_units
float64 raw_air
float64 calib_a
float64 calib_b
"""
GAS_SENSOR = "olfaction_msgs/msg/GasSensor"
UNITS = {0: "unknown", 1: "V", 2: "A", 3: "ppm", 4: "ppb", 5: "ohm", 100: "°C", 101: "%RH", 255: "not valid"}
OHM, NOT_GAS = 5, (100, 101, 255)
MOX_R0_OHM = 50_000.0  # the clean-air resistance MAPIRlab's conversion divides by
GAS_TYPES = (GAS_SENSOR, "std_msgs/msg/Float64", "std_msgs/msg/Float32")
POSE_TYPES = ("geometry_msgs/msg/PoseWithCovarianceStamped", "nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")


@dataclasses.dataclass(frozen=True)
class Readings:
    """A bag's gas readings with positions: ``t`` ``(T,)`` seconds since the first reading, ``x``, ``y`` ``(T,)``
    metres in the pose frame, ``value`` ``(T,)`` (``units``), ``index`` ``(T,)`` each reading's message number on
    the gas topic (from 1), ``skipped``: ``(index, reason)`` of the readings left out by ``skip_bad``; ``start_s``
    the first reading's stamp (s), and the topics' types."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    value: np.ndarray
    index: np.ndarray
    skipped: tuple[tuple[int, str], ...]
    units: tuple[str, ...]
    start_s: float
    gas_type: str
    pose_type: str


def is_bag(path) -> bool:
    """Whether ``path`` is a rosbag2: a directory with ``metadata.yaml``, or an ``.mcap`` / ``.db3`` file."""
    path = Path(path)
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix in (".mcap", ".db3")


def typestore():
    """The ``rosbags`` type store the bags are read with: ROS 2's standard messages and ``GasSensor``."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.LATEST)
    store.register(get_types_from_msg(GAS_SENSOR_MSG, GAS_SENSOR))
    return store


def gas_value(msg, msgtype: str) -> tuple[float, str]:
    """``(value, unit)`` of one gas message; ``ValueError`` for one that is no gas concentration."""
    if msgtype != GAS_SENSOR:
        return float(msg.data), "unknown"
    units = int(msg.raw_units)
    name = UNITS.get(units, f"code {units}")
    if units in NOT_GAS:
        raise ValueError(f"raw_units {units} ({name}) is not a gas reading")
    raw = float(msg.raw)
    if units != OHM:
        return raw, name
    a, b = float(msg.calib_a), float(msg.calib_b)
    if not (a > 0 and b != 0 and math.isfinite(a) and math.isfinite(b)):
        raise ValueError(f"a reading in ohms needs calib_a > 0 and calib_b != 0 to become ppm (got {a:g}, {b:g})")
    if not raw > 0:
        raise ValueError(f"a resistance of {raw:g} ohm")
    return (raw / MOX_R0_OHM / a) ** (1.0 / b), "ppm"


def _stamp(msg, received_ns: int) -> float:
    header = getattr(msg, "header", None)
    if header is not None and (header.stamp.sec or header.stamp.nanosec):
        return header.stamp.sec + 1e-9 * header.stamp.nanosec
    return 1e-9 * received_ns


def _position(msg, msgtype: str) -> tuple[float, float]:
    pose = msg.pose.pose if msgtype != "geometry_msgs/msg/PoseStamped" else msg.pose
    return float(pose.position.x), float(pose.position.y)


def _connection(reader, topic: str, accepted, path, what: str):
    found = [c for c in reader.connections if c.topic == topic]
    if not found:
        listing = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections) or "none"
        raise ValueError(f"{path}: no {what} topic {topic!r} in the bag; its topics: {listing}")
    bad = [c.msgtype for c in found if c.msgtype not in accepted]
    if bad:
        raise ValueError(f"{path}: the {what} topic {topic} is {bad[0]}, expected one of {', '.join(accepted)}")
    return found


def read(path, pose_topic: str, gas_topic: str, *, max_pose_gap: float = 1.0, skip_bad: bool = False) -> Readings:
    """The gas readings of the bag at ``path`` (a rosbag2 directory, or its ``.mcap`` / ``.db3`` file), each at
    the pose interpolated at its stamp.

    Raises:
        ValueError: not a readable bag, a topic missing (the bag's topics listed) or of a type not accepted, no
            pose, and — naming the reading's message number and time, unless ``skip_bad`` skips and lists it —
            a reading with no pose within ``max_pose_gap`` s on either side, a non-finite value, or one that is
            no gas concentration (:func:`gas_value`).
        ImportError: ``rosbags`` is not installed (``pip install 'gsljax[ros]'``).
    """
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise ImportError("reading a bag needs rosbags: pip install 'gsljax[ros]'") from None
    if not max_pose_gap > 0:
        raise ValueError(f"max_pose_gap: must be > 0 s, got {max_pose_gap}")
    path = Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=typestore())
        reader.open()
    except Exception as err:  # rosbags' own errors: not a bag, a broken one, an unknown storage
        raise ValueError(f"{path}: cannot read the bag ({type(err).__name__}: {err})") from None
    try:
        pose_cons = _connection(reader, pose_topic, POSE_TYPES, path, "pose")
        gas_cons = _connection(reader, gas_topic, GAS_TYPES, path, "gas")
        poses, gas = [], []
        for con, received, raw in reader.messages(connections=pose_cons + gas_cons):
            msg = reader.deserialize(raw, con.msgtype)
            if con.topic == pose_topic:
                poses.append((_stamp(msg, received), *_position(msg, con.msgtype)))
            else:
                gas.append((_stamp(msg, received), msg, con.msgtype))
    finally:
        reader.close()
    if not poses:
        raise ValueError(f"{path}: no message on the pose topic {pose_topic}")
    if not gas:
        raise ValueError(f"{path}: no message on the gas topic {gas_topic}")
    pose = np.asarray(sorted(poses), np.float64)  # (P, 3): t, x, y in time order
    rows, skipped, units = [], [], set()
    for k, (t, msg, msgtype) in enumerate(sorted(gas, key=lambda g: g[0]), 1):
        try:
            value, unit = gas_value(msg, msgtype)
            if not math.isfinite(value):
                raise ValueError(f"value {value} is not finite")
            j = int(np.searchsorted(pose[:, 0], t, side="right"))  # pose[j - 1] at or before t, pose[j] after
            before = pose[j - 1] if j > 0 else None
            after = pose[j] if j < len(pose) else None
            if before is not None and before[0] == t:
                xy = before[1:]
            elif before is None or after is None:
                side = "before the first" if before is None else "after the last"
                raise ValueError(f"the reading is {side} pose on {pose_topic}")
            elif after[0] - before[0] > max_pose_gap:
                raise ValueError(
                    f"the poses around it are {after[0] - before[0]:.3g} s apart (a gap in {pose_topic} longer "
                    f"than max_pose_gap {max_pose_gap:g} s)"
                )
            else:
                w = (t - before[0]) / (after[0] - before[0])
                xy = (1 - w) * before[1:] + w * after[1:]
        except ValueError as err:
            if not skip_bad:
                raise ValueError(f"{path} {gas_topic} message {k} (t = {t:.3f} s): {err}") from None
            skipped.append((k, str(err)))
            continue
        rows.append((t, xy[0], xy[1], value, k))
        units.add(unit)
    if not rows:
        raise ValueError(f"{path}: no reading on {gas_topic} with a pose ({len(skipped)} skipped)")
    a = np.asarray(rows, np.float64)
    return Readings(
        t=a[:, 0] - a[0, 0],
        x=a[:, 1],
        y=a[:, 2],
        value=a[:, 3],
        index=a[:, 4].astype(np.int64),
        skipped=tuple(skipped),
        units=tuple(sorted(units)),
        start_s=float(a[0, 0]),
        gas_type=gas_cons[0].msgtype,
        pose_type=pose_cons[0].msgtype,
    )
