"""The robot's side of a live mission: a rosbridge connection (``roslibpy`` 2.x, the ``[ros]`` extra) that
listens to the pose and gas topics, sends Nav2 ``NavigateToPose`` goals and publishes the estimate.

:class:`Link` keeps the latest pose and every gas reading with the time it arrived (this host's clock); a lost
connection is reconnected by ``roslibpy`` (its topics resubscribed), and :attr:`Link.drops` counts the losses so
that a goal or a dwell caught by one is done again. Message handling is tolerant across ROS 2 distributions:
a goal's result is its ``GoalStatus`` (4 succeeded), with Jazzy's and Kilted's ``error_code`` / ``error_msg``
when present (Humble's result is empty).
"""

from __future__ import annotations

import json
import math
import threading
import time
from types import SimpleNamespace
from urllib.parse import urlparse

import numpy as np

from gsljax.field import bag

POSE_TYPES = bag.POSE_TYPES[:2]  # AMCL's PoseWithCovarianceStamped, nav_msgs/Odometry
GAS_TYPES = bag.GAS_TYPES[:2]  # olfaction_msgs/GasSensor, std_msgs/Float64
ANEMOMETER = "olfaction_msgs/msg/Anemometer"
NAVIGATE = "nav2_msgs/action/NavigateToPose"
SUCCEEDED, CANCELED, ABORTED = 4, 5, 6
STATUS = {0: "unknown", 1: "accepted", 2: "executing", 3: "canceling", 4: "succeeded", 5: "canceled", 6: "aborted"}


class LinkError(RuntimeError):
    """What a mission cannot go on without (no rosbridge, a topic missing or of a wrong type, no pose)."""


class Link:
    """A connection to rosbridge at ``url`` listening to ``pose_topic`` and ``gas_topic`` (and ``anemometer_topic``:
    ``olfaction_msgs/msg/Anemometer``, each reading's ``wind_direction`` the yaw the wind blows towards, as MAPIRlab's
    GSL server reads it, in the robot's frame — turned into ``map`` by the robot's yaw — or, with
    ``anemometer_in_map``, in ``map`` already).

    Raises:
        LinkError: no connection within ``timeout`` s, either topic unknown to the robot (its topics listed) or of
            a type a mission cannot read.
        ImportError: ``roslibpy`` is not installed (``pip install 'gsljax[ros]'``).
    """

    def __init__(self, url: str, pose_topic: str, gas_topic: str, *, timeout: float = 10.0, anemometer_topic=None,
                 anemometer_in_map: bool = False, action: str = "/navigate_to_pose"):  # fmt: skip
        host, port = self.address(url)
        try:
            import roslibpy
        except ImportError:
            raise ImportError("a live mission needs roslibpy: pip install 'gsljax[ros]'") from None
        self._roslibpy = roslibpy
        self.pose_topic, self.gas_topic, self.action = pose_topic, gas_topic, action
        self.url, self.drops, self._lock = url, 0, threading.Lock()
        self.pose, self.readings, self.units, self.winds, self.yaw = None, [], set(), [], 0.0
        self.rejected, self.rejected_why = 0, None  # gas messages that were no concentration, the first's reason
        self._in_map = anemometer_in_map
        self.ros = roslibpy.Ros(host=host, port=port)
        try:
            self.ros.run(timeout=timeout)
        except Exception as err:
            raise LinkError(f"--rosbridge {url}: no connection within {timeout:g} s ({type(err).__name__})") from None
        self.ros.on("close", self._dropped)
        try:
            service = roslibpy.Service(self.ros, "/rosapi/topics", "rosapi/Topics")
            listed = service.call(roslibpy.ServiceRequest(), timeout=timeout)
        except Exception as err:
            raise LinkError(f"--rosbridge {url}: rosapi's /rosapi/topics did not answer ({err})") from None
        types = dict(zip(listed["topics"], listed["types"], strict=False))
        self.pose_type = self._check(types, pose_topic, POSE_TYPES, "--pose-topic")
        self.gas_type = self._check(types, gas_topic, GAS_TYPES, "--gas-topic")
        self._pose_sub = roslibpy.Topic(self.ros, pose_topic, self.pose_type)
        self._pose_sub.subscribe(self._on_pose)
        self._gas_sub = roslibpy.Topic(self.ros, gas_topic, self.gas_type)
        self._gas_sub.subscribe(self._on_gas)
        if anemometer_topic is not None:
            self._check(types, anemometer_topic, (ANEMOMETER,), "--anemometer-topic")
            self._wind_sub = roslibpy.Topic(self.ros, anemometer_topic, ANEMOMETER)
            self._wind_sub.subscribe(self._on_wind)
        self._action = None
        self._publishers = {}

    @staticmethod
    def address(url: str) -> tuple[str, int]:
        """``(host, port)`` of a ``ws://HOST:PORT`` address (port 9090 by default); ``ValueError`` otherwise."""
        parsed = urlparse(url)
        if parsed.scheme not in ("ws", "wss") or not parsed.hostname:
            raise ValueError(f"--rosbridge: expected ws://HOST:PORT, got {url!r}")
        return parsed.hostname, parsed.port or 9090

    @staticmethod
    def _check(types, topic, accepted, option):
        if topic not in types:
            listing = ", ".join(f"{t} ({ty})" for t, ty in sorted(types.items())) or "none"
            raise LinkError(f"{option} {topic}: no such topic on the robot; its topics: {listing}")
        if types[topic] not in accepted:
            raise LinkError(f"{option} {topic} is {types[topic]}, expected one of {', '.join(accepted)}")
        return types[topic]

    def _dropped(self, *_):
        with self._lock:
            self.drops += 1

    def _on_pose(self, msg):
        p, q = msg["pose"]["pose"]["position"], msg["pose"]["pose"]["orientation"]
        yaw = math.atan2(2 * (q["w"] * q["z"] + q["x"] * q["y"]), 1 - 2 * (q["y"] ** 2 + q["z"] ** 2))
        with self._lock:
            self.pose, self.yaw = (time.monotonic(), float(p["x"]), float(p["y"])), yaw

    def _on_wind(self, msg):
        speed, towards = float(msg["wind_speed"]), float(msg["wind_direction"])
        if not (math.isfinite(speed) and math.isfinite(towards)):
            return
        with self._lock:
            a = towards + (0.0 if self._in_map else self.yaw)
            self.winds.append((time.monotonic(), speed * math.cos(a), speed * math.sin(a)))

    def wind_between(self, t0: float, t1: float):
        """The mean wind vector ``(wx, wy)`` (m/s, ``map``) of the anemometer's readings that arrived between
        ``t0`` and ``t1``, or ``None``."""
        with self._lock:
            w = [(x, y) for t, x, y in self.winds if t0 <= t <= t1]
        return tuple(np.mean(w, axis=0).tolist()) if w else None

    def _on_gas(self, msg):
        received = time.monotonic()
        try:
            fields = {k: v for k, v in msg.items() if k != "header"}
            value, unit = bag.gas_value(SimpleNamespace(**fields), self.gas_type)
            if not np.isfinite(value):
                raise ValueError(f"a reading of {value!r}")
        except (ValueError, TypeError, KeyError, AttributeError) as err:
            # No concentration (the replay refuses it naming it): live it is not used, but counted and its reason
            # kept (mission.json's gas_rejected; the silent-topic error names it).
            with self._lock:
                self.rejected += 1
                self.rejected_why = self.rejected_why or f"{type(err).__name__}: {err}"
            return
        with self._lock:
            self.readings.append((received, value))
            self.units.add(unit)

    @property
    def connected(self) -> bool:
        return bool(self.ros.is_connected)

    def wait_connected(self, timeout: float) -> None:
        """Returns once connected (``roslibpy`` reconnects by itself); ``LinkError`` after ``timeout`` s."""
        end = time.monotonic() + timeout
        while not self.connected:
            if time.monotonic() > end:
                raise LinkError(f"--rosbridge {self.url}: the connection was lost and not back within {timeout:g} s")
            time.sleep(0.05)

    def wait_pose(self, timeout: float, since: float = -np.inf):
        """The latest pose ``(x, y)`` (the pose topic's frame) received after ``since``; ``LinkError`` after
        ``timeout`` s without one."""
        end = time.monotonic() + timeout
        while True:
            with self._lock:
                pose = self.pose
            if pose is not None and pose[0] > since:
                return pose[1], pose[2]
            if time.monotonic() > end:
                raise LinkError(f"no pose on {self._pose_sub.name} within {timeout:g} s")
            time.sleep(0.02)

    def silent(self, seconds: float) -> str:
        """The one-line reason of a gas topic that gave no usable reading for ``seconds`` s."""
        why = f"no gas reading on {self.gas_topic} for {seconds:.3g} s"
        if self.rejected:
            why += f"; {self.rejected} message(s) were no concentration (the first: {self.rejected_why})"
        return why

    def readings_between(self, t0: float, t1: float) -> list[float]:
        with self._lock:
            return [v for t, v in self.readings if t0 <= t <= t1]

    def navigate(self, x: float, y: float, timeout: float) -> dict:
        """Sends a ``NavigateToPose`` goal (to the link's ``action``) to ``(x, y)`` in ``map`` and waits for its
        result: ``{"status",
        "code", "error_code", "error_msg"}`` (``status`` ``"timeout"`` and the goal cancelled after ``timeout`` s
        without one, ``"dropped"`` when the connection was lost meanwhile: the caller sends it again)."""
        rl = self._roslibpy
        if self._action is None:
            self._action = rl.ActionClient(self.ros, self.action, NAVIGATE)
        now = time.time()
        goal = rl.Goal({
            "pose": {
                "header": {"stamp": {"sec": int(now), "nanosec": int((now % 1) * 1e9)}, "frame_id": "map"},
                "pose": {"position": {"x": float(x), "y": float(y), "z": 0.0},
                         "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
            },
            "behavior_tree": "",
        })  # fmt: skip
        done, out = threading.Event(), {}

        def finish(result):
            values = result.get("values", {}) if hasattr(result, "get") else {}
            code = result.get("status") if hasattr(result, "get") else None
            code = int(getattr(code, "value", code)) if code is not None else 0
            values = values if isinstance(values, dict) else {}
            inner = values.get("result", values) if isinstance(values.get("result"), dict) else values
            out.update(status=STATUS.get(code, f"status {code}"), code=code, error_code=inner.get("error_code"),
                       error_msg=inner.get("error_msg"))  # fmt: skip
            done.set()

        drops = self.drops
        goal_id = self._action.send_goal(goal, finish, lambda _: None, finish)
        end = time.monotonic() + timeout
        while not done.wait(0.05):
            if self.drops != drops:
                return {"status": "dropped", "code": None, "error_code": None, "error_msg": None}
            if time.monotonic() > end:
                try:
                    self._action.cancel_goal(goal_id)
                except Exception:
                    pass
                return {"status": "timeout", "code": None, "error_code": None, "error_msg": None}
        return out

    def publish(self, topic: str, msgtype: str, msg: dict) -> None:
        if topic not in self._publishers:
            self._publishers[topic] = self._roslibpy.Topic(self.ros, topic, msgtype)
            self._publishers[topic].advertise()
        self._publishers[topic].publish(self._roslibpy.Message(msg))

    def close(self) -> None:
        try:
            self.ros.terminate()
        except Exception:
            pass


def occupancy_grid(source_map, cell_m: float, origin) -> dict:
    """``nav_msgs/OccupancyGrid`` of a source map ``(NX, NY)``: 0–100 of its largest value, row-major in ``y``
    (``data[y·NX + x]``), the cells ``cell_m`` apart from ``origin`` in ``map``, for RViz."""
    m = np.maximum(np.asarray(source_map, float), 0.0)
    top = m.max()
    scaled = np.zeros_like(m) if not top > 0 else np.rint(100 * m / top)
    now = time.time()
    return {
        "header": {"stamp": {"sec": int(now), "nanosec": int((now % 1) * 1e9)}, "frame_id": "map"},
        "info": {
            "map_load_time": {"sec": 0, "nanosec": 0},
            "resolution": float(cell_m),
            "width": int(m.shape[0]),
            "height": int(m.shape[1]),
            "origin": {
                "position": {"x": float(origin[0]), "y": float(origin[1]), "z": 0.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            },
        },  # fmt: skip
        "data": scaled.T.astype(int).ravel().tolist(),
    }


def sources_message(sources, origin) -> dict:
    """``std_msgs/String``: the candidate sources as JSON, their positions in ``map``."""
    out = [dict(s, x_map=s["x"] + float(origin[0]), y_map=s["y"] + float(origin[1])) for s in sources]
    return {"data": json.dumps(out)}
