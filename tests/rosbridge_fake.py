"""A fake rosbridge server for the tests: a WebSocket server on 127.0.0.1 (RFC 6455, text frames) speaking the
rosbridge v2 JSON protocol's operations that a mission uses — ``subscribe`` / ``unsubscribe``, ``advertise`` /
``publish``, ``call_service`` (rosapi's ``/rosapi/topics`` and ``/rosapi/topic_type``), ``send_action_goal`` →
``action_feedback`` / ``action_result`` with a GoalStatus, and ``cancel_action_goal`` — backed by a simulated robot.

A goal drives the robot to the goal's point (in ``drive_s``; meanwhile the gas topic reads :data:`DRIVING`, which
no measurement may hold); the goals numbered in ``abort`` (from 1) are aborted (status 6, Jazzy's error fields) and
those in ``silent`` never answered. The pose topic (AMCL's type) gives the robot's position (``quiet_pose``: none),
the gas topic (``olfaction_msgs/GasSensor`` in ppm) the truth ``field`` of the cell it stands in.
``drop_after_goal`` closes the client's socket once, right after that goal's result (the robot standing there),
``drop_during_goal`` once while that goal drives (it then never answers it). With ``wind`` (m/s, ``map``) an
anemometer (:data:`ANEMOMETER_TOPIC`) reads it in the robot's frame, the robot facing ``yaw`` (rad). Everything
published to the server is kept in :attr:`FakeRosbridge.published`.

``fleet``: several robots, ``{namespace: start}``, each with its topics and its ``NavigateToPose`` action under
``/namespace`` (``/robot1/amcl_pose``, ``/robot1/navigate_to_pose``); a goal is that robot's, its gas that
robot's cell. :attr:`FakeRosbridge.shared` lists every moment a robot arrived in a cell another one stood in.
"""

from __future__ import annotations

import base64
import hashlib
import json
import socket
import struct
import threading
import time

import numpy as np

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
DRIVING = 1e6  # what the gas sensor reads while the robot drives
POSE_TYPE = "geometry_msgs/msg/PoseWithCovarianceStamped"
GAS_TYPE = "olfaction_msgs/msg/GasSensor"
ANEMOMETER_TOPIC = "/Anemometer/WindSensor_reading"


class _Client:
    def __init__(self, sock):
        self.sock, self.lock, self.open = sock, threading.Lock(), True

    def send(self, obj) -> None:
        data = json.dumps(obj).encode()
        n = len(data)
        head = bytes([0x81]) + (bytes([n]) if n < 126 else bytes([126]) + struct.pack(">H", n) if n < 65536
                                else bytes([127]) + struct.pack(">Q", n))  # fmt: skip
        with self.lock:
            if self.open:
                try:
                    self.sock.sendall(head + data)
                except OSError:
                    self.open = False

    def recv_exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def recv(self):
        """The next text message (a ping answered, a close returning ``None``)."""
        parts = []
        while True:
            b0, b1 = self.recv_exact(2)
            op, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self.recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self.recv_exact(8))[0]
            mask = self.recv_exact(4) if b1 & 0x80 else b"\0\0\0\0"
            data = bytes(c ^ mask[i % 4] for i, c in enumerate(self.recv_exact(n)))
            if op == 8:
                return None
            if op == 9:
                with self.lock:
                    self.sock.sendall(bytes([0x8A, len(data)]) + data)
                continue
            parts.append(data)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def close(self) -> None:
        with self.lock:
            self.open = False
            try:
                self.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self.sock.close()


class FakeRosbridge:
    """The server and its robot. ``field`` ``(NX, NY)`` the truth on the area's cells of side ``cell_m``, the
    area's lower-left corner at ``origin`` in the map frame; the robot starts at ``start`` (map frame)."""

    def __init__(self, field, cell_m: float, origin, start, *, abort=(), silent=(), drive_s=0.05,
                 drop_after_goal=None, drop_during_goal=None, quiet_pose=False, rate_hz=40.0, topics=None,
                 wind=None, yaw=0.0, fleet=None, silent_after_goal=None, gas_units=3):  # fmt: skip
        self.field, self.cell_m = np.asarray(field, float), float(cell_m)
        self.origin = np.asarray(origin, float)
        self.fleet = {"": start} if fleet is None else dict(fleet)
        self.where = {ns: np.asarray(p, float) for ns, p in self.fleet.items()}  # each robot's position (map)
        self.busy = dict.fromkeys(self.fleet, False)  # each robot driving
        self.by_robot = {ns: [] for ns in self.fleet}  # each robot's goals
        self.shared = []
        # The gas topic falls silent once goal ``silent_after_goal`` has been sent; its readings are in ``gas_units``
        # (olfaction_msgs' raw_units: 3 ppm; 100 °C is no gas reading).
        self.silent_after_goal, self.gas_units = silent_after_goal, gas_units
        self.abort, self.silent = set(abort), set(silent)
        self.drive_s, self.drop_after_goal, self.drop_during_goal = drive_s, drop_after_goal, drop_during_goal
        self.rate_hz, self.quiet_pose = rate_hz, quiet_pose
        prefixes = [f"/{ns}" if ns else "" for ns in self.fleet]
        self.topics = topics or {
            t: ty
            for pre in prefixes
            for t, ty in ((f"{pre}/amcl_pose", POSE_TYPE), (f"{pre}/PID/Sensor_reading", GAS_TYPE))
        }
        self.wind, self.yaw = wind, float(yaw)
        if wind is not None:
            self.topics.update({f"{pre}{ANEMOMETER_TOPIC}": "olfaction_msgs/msg/Anemometer" for pre in prefixes})
        self.goals, self.published, self.advertised, self.connections = [], [], {}, 0
        self._subs, self._lock, self._stop = {}, threading.Lock(), threading.Event()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self.url = f"ws://127.0.0.1:{self.port}"
        threading.Thread(target=self._accept, daemon=True).start()
        threading.Thread(target=self._publish_loop, daemon=True).start()

    @property
    def pos(self):
        """The (one) robot's position (map)."""
        return self.where[""]

    @property
    def driving(self) -> bool:
        return any(self.busy.values())

    def close(self) -> None:
        self._stop.set()
        try:
            self._server.shutdown(socket.SHUT_RDWR)  # wakes the accepting thread
        except OSError:
            pass
        self._server.close()

    def cell(self, xy_map):
        c = np.floor((np.asarray(xy_map, float) - self.origin) / self.cell_m).astype(int)
        return tuple(np.clip(c, 0, np.array(self.field.shape) - 1).tolist())

    def truth_at(self, xy_map) -> float:
        return float(self.field[self.cell(xy_map)])

    # The WebSocket side.
    def _accept(self):
        while not self._stop.is_set():
            try:
                sock, _ = self._server.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(sock,), daemon=True).start()

    def _serve(self, sock):
        request = b""
        while b"\r\n\r\n" not in request:
            chunk = sock.recv(4096)
            if not chunk:
                return sock.close()
            request += chunk
        key = next(line.split(":", 1)[1].strip() for line in request.decode().split("\r\n")
                   if line.lower().startswith("sec-websocket-key"))  # fmt: skip
        accept = base64.b64encode(hashlib.sha1((key + GUID).encode()).digest()).decode()
        sock.sendall(("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                      f"Sec-WebSocket-Accept: {accept}\r\n\r\n").encode())  # fmt: skip
        client = _Client(sock)
        self.connections += 1
        try:
            while True:
                text = client.recv()
                if text is None:
                    break
                self._handle(client, json.loads(text))
        except (ConnectionError, OSError):
            pass
        finally:
            with self._lock:
                for subs in self._subs.values():
                    subs.discard(client)
            client.close()

    # The rosbridge side.
    def _handle(self, client, msg):
        op = msg.get("op")
        if op == "subscribe":
            with self._lock:
                self._subs.setdefault(msg["topic"], set()).add(client)
        elif op == "unsubscribe":
            with self._lock:
                self._subs.get(msg["topic"], set()).discard(client)
        elif op == "advertise":
            self.advertised[msg["topic"]] = msg["type"]
        elif op == "publish":
            self.published.append((msg["topic"], msg["msg"]))
        elif op == "call_service":
            names = sorted(self.topics)
            values = ({"topics": names, "types": [self.topics[n] for n in names]} if msg["service"] == "/rosapi/topics"
                      else {"type": self.topics.get(msg["args"].get("topic"), "")})  # fmt: skip
            client.send({"op": "service_response", "id": msg.get("id"), "service": msg["service"], "values": values,
                         "result": True})  # fmt: skip
        elif op == "send_action_goal":
            threading.Thread(target=self._goal, args=(client, msg), daemon=True).start()
        elif op == "cancel_action_goal":
            client.send({"op": "action_result", "id": msg.get("id"), "action": msg.get("action"), "values": {},
                         "status": 5, "result": True})  # fmt: skip

    def _goal(self, client, msg):
        p = msg["args"]["pose"]
        target = np.array([p["pose"]["position"]["x"], p["pose"]["position"]["y"]], float)
        assert p["header"]["frame_id"] == "map" and msg["action_type"] == "nav2_msgs/action/NavigateToPose"
        ns = next(ns for ns in self.fleet if msg["action"].startswith(f"/{ns}/" if ns else "/"))
        cell = self.cell(target)
        with self._lock:
            self.goals.append((target.tolist(), cell))
            self.by_robot[ns].append((target.tolist(), cell))
            n = len(self.goals)
        if n in self.silent:
            return  # rosbridge can fail to answer a rejected goal
        if n in self.abort:
            status, values = 6, {"error_code": 203, "error_msg": "no valid path"}  # Jazzy's result fields
        else:
            self.busy[ns] = True
            client.send({"op": "action_feedback", "id": msg["id"], "action": msg["action"],
                         "values": {"distance_remaining": float(np.linalg.norm(target - self.where[ns]))}})  # fmt: skip
            time.sleep(self.drive_s)
            if self.drop_during_goal is not None and n == self.drop_during_goal:
                self.drop_during_goal = None
                self.busy[ns] = False
                client.close()  # the goal's result is lost with the connection
                return
            with self._lock:
                if any(self.cell(q) == cell for o, q in self.where.items() if o != ns):
                    self.shared.append((ns, cell))
                self.where[ns] = target
            time.sleep(1.5 / self.rate_hz)  # the pose topic has the new position before the result
            self.busy[ns] = False
            status, values = 4, {}
        client.send({"op": "action_result", "id": msg["id"], "action": msg["action"], "values": values,
                     "status": status, "result": True})  # fmt: skip
        if self.drop_after_goal is not None and n == self.drop_after_goal:
            self.drop_after_goal = None
            time.sleep(0.02)
            client.close()

    def _publish_loop(self):
        while not self._stop.wait(1.0 / self.rate_hz):
            now = time.time()
            stamp = {"sec": int(now), "nanosec": int((now % 1) * 1e9)}
            with self._lock:
                subs = {t: set(c) for t, c in self._subs.items()}
            for ns in self.fleet:
                pre = f"/{ns}" if ns else ""
                for topic, msg in self._messages(ns, pre, stamp):
                    for client in subs.get(topic, ()):
                        client.send({"op": "publish", "topic": topic, "msg": msg})

    def _messages(self, ns, pre, stamp):
        """Robot ``ns``'s pose, gas reading (and the anemometer's) now, as ``(topic, message)``."""
        x, y = self.where[ns]
        pose = {"header": {"stamp": stamp, "frame_id": "map"},
                "pose": {"pose": {"position": {"x": x, "y": y, "z": 0.0},
                                  "orientation": {"x": 0.0, "y": 0.0, "z": np.sin(self.yaw / 2),
                                                  "w": np.cos(self.yaw / 2)}},
                         "covariance": [0.0] * 36}}  # fmt: skip
        if self.topics.get(f"{pre}/amcl_pose") == "nav_msgs/msg/Odometry":  # the same pose, as odometry
            zero = {"x": 0.0, "y": 0.0, "z": 0.0}
            pose.update(child_frame_id="base_link", twist={"twist": {"linear": zero, "angular": zero},
                                                           "covariance": [0.0] * 36})  # fmt: skip
        raw = DRIVING if self.busy[ns] else self.truth_at(self.where[ns])
        gas = {"header": {"stamp": stamp, "frame_id": "pid"}, "technology": 51, "manufacturer": 0, "mpn": 0,
               "raw": raw, "raw_units": self.gas_units, "raw_air": 0.0, "calib_a": 0.0, "calib_b": 0.0}  # fmt: skip
        live = self.silent_after_goal is None or len(self.goals) < self.silent_after_goal
        out = ([(f"{pre}/PID/Sensor_reading", gas)] if live else []) + ([] if self.quiet_pose else
                                                                          [(f"{pre}/amcl_pose", pose)])  # fmt: skip
        if self.wind is not None:  # the wind's speed and the yaw it blows towards, in the robot's frame
            towards = float(np.arctan2(self.wind[1], self.wind[0])) - self.yaw
            out.append((f"{pre}{ANEMOMETER_TOPIC}", {"header": {"stamp": stamp, "frame_id": "anemometer"},
                                                     "sensor_label": "fake", "wind_speed": float(np.hypot(*self.wind)),
                                                     "wind_direction": towards}))  # fmt: skip
        return out
