#!/usr/bin/env python3
"""A fake Spot for tests: the real Spot SDK talks to in-process gRPC services on 127.0.0.1.

The services are the SDK's own generated servicers (`bosdyn.api.*_service_pb2_grpc`) on one
`grpc.server` with a self-signed TLS certificate (made with the `openssl` command) that names
every `*.spot.robot` authority, so a client connects exactly as to a robot:

    sdk = bosdyn.client.create_standard_sdk("test", cert_resource_glob=fake.cert_path)
    robot = sdk.create_robot("127.0.0.1")
    robot.update_secure_channel_port(fake.port)
    robot.authenticate(fake.username, fake.password)

(`spot_client.SpotSession(host, user, password, port=..., cert=...)` does the same.)

What is simulated: one body on flat ground whose pose (x, y, yaw in the odom frame, which is
also the simulator's world frame) moves over a short time to where a trajectory command or a
GraphNav `navigate_to` sends it, or with a velocity command; a vision frame fixed to odom at an
offset; the five fisheye cameras (pinhole intrinsics, body -> sensor transforms, JPEG images);
a GraphNav map with a waypoint named `Goal_Pose` (and a second one, so the graph has an edge).
The images come from `lastmeter sim render` of the body's pose (`SimImages`), or from a
synthetic pattern that changes with the pose (`SyntheticImages`, no binary needed).

Hooks for tests: `drop_connection()` (every call fails as UNAVAILABLE, as when the network
goes), `press_estop()` (another e-stop endpoint, e.g. the operator's, stops the robot),
`commands` (every robot command and navigation the fake executed), `captures` (the body pose
of every image capture).

    python3 tools/fake_spot.py [--lastmeter BIN] [--scene S]

serves until interrupted and prints one JSON line: host, port, cert, user, password.
"""

import argparse
import io
import itertools
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from concurrent import futures

import grpc
import numpy as np
from bosdyn.api import (
    auth_pb2, auth_service_pb2_grpc, basic_command_pb2, directory_pb2, directory_service_pb2_grpc,
    estop_pb2, estop_service_pb2_grpc, geometry_pb2, header_pb2, image_pb2, image_service_pb2_grpc,
    lease_pb2, lease_service_pb2_grpc, power_pb2, power_service_pb2_grpc, robot_command_pb2,
    robot_command_service_pb2_grpc, robot_id_pb2, robot_id_service_pb2_grpc, robot_state_pb2,
    robot_state_service_pb2_grpc, time_sync_pb2, time_sync_service_pb2_grpc,
)
from bosdyn.api.graph_nav import graph_nav_pb2, graph_nav_service_pb2_grpc, map_pb2
from bosdyn.client.frame_helpers import BODY_FRAME_NAME, ODOM_FRAME_NAME, VISION_FRAME_NAME
from bosdyn.client.math_helpers import Quat, SE3Pose

GOAL_WAYPOINT_NAME = "Goal_Pose"

# Authorities a client reaches: the SDK's bootstrap ones and one per listed service.
SERVICES = {
    # service name: (service type, authority)
    "auth": ("bosdyn.api.AuthService", "auth.spot.robot"),
    "robot-id": ("bosdyn.api.RobotIdService", "id.spot.robot"),
    "directory": ("bosdyn.api.DirectoryService", "api.spot.robot"),
    "time-sync": ("bosdyn.api.TimeSyncService", "api.spot.robot"),
    "lease": ("bosdyn.api.LeaseService", "api.spot.robot"),
    "estop": ("bosdyn.api.EstopService", "estop.spot.robot"),
    "power": ("bosdyn.api.PowerService", "power.spot.robot"),
    "robot-state": ("bosdyn.api.RobotStateService", "state.spot.robot"),
    "robot-command": ("bosdyn.api.RobotCommandService", "command.spot.robot"),
    "image": ("bosdyn.api.ImageService", "api.spot.robot"),
    "graph-nav-service": ("bosdyn.api.graph_nav.GraphNavService", "graph-nav.spot.robot"),
}
# Calls that need no user token (the SDK calls them before it has one).
OPEN_SERVICES = ("bosdyn.api.AuthService", "bosdyn.api.RobotIdService")


# ---------------------------------------------------------------------------
# Poses on the ground plane
# ---------------------------------------------------------------------------

def wrap(a):
    """An angle wrapped to (-pi, pi], as src/sim/expert.rs wraps it."""
    r = math.fmod(a + math.pi, 2 * math.pi)
    if r < 0:
        r += 2 * math.pi
    r -= math.pi
    return r + 2 * math.pi if r <= -math.pi else r


def compose(a, b):
    """a * b for SE2 poses (x, y, yaw): b given in a's frame."""
    s, c = math.sin(a[2]), math.cos(a[2])
    return (a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap(a[2] + b[2]))


def relative(p, frame):
    """p in frame's coordinates (the same arithmetic as `Pose::relative_to` in src/sim/expert.rs)."""
    dx, dy = p[0] - frame[0], p[1] - frame[1]
    s, c = math.sin(frame[2]), math.cos(frame[2])
    return (c * dx + s * dy, -s * dx + c * dy, wrap(p[2] - frame[2]))


def inverse(p):
    return relative((0.0, 0.0, 0.0), p)


def se3(p, z=0.0):
    return SE3Pose(p[0], p[1], z, Quat.from_yaw(p[2]))


def now_timestamp(t=None):
    from google.protobuf.timestamp_pb2 import Timestamp
    ts = Timestamp()
    ts.FromNanoseconds(int((time.time() if t is None else t) * 1e9))
    return ts


def quat_from_axes(x_axis, y_axis, z_axis):
    """The rotation whose columns are a sensor frame's axes in the body frame, as a Quat."""
    m = np.array([x_axis, y_axis, z_axis], dtype=float).T
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    if w > 1e-6:
        return Quat(w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w))
    # 180 degree rotations (the right camera): the axis from the largest diagonal entry.
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    v = [0.0, 0.0, 0.0]
    v[i] = math.sqrt(max(0.0, 1 + m[i, i] - m[j, j] - m[k, k])) / 2
    v[j] = (m[j, i] + m[i, j]) / (4 * v[i])
    v[k] = (m[k, i] + m[i, k]) / (4 * v[i])
    return Quat((m[k, j] - m[j, k]) / (4 * v[i]), *v)


# ---------------------------------------------------------------------------
# Cameras
# ---------------------------------------------------------------------------

class FakeCamera:
    """One fisheye camera as Spot's image service describes it (pinhole model)."""

    def __init__(self, source, frame, body_T_sensor, width=640, height=480, fx=330.0, fy=330.0, cx=None, cy=None):
        self.source, self.frame, self.body_T_sensor = source, frame, body_T_sensor
        self.width, self.height = width, height
        self.fx, self.fy = fx, fy
        self.cx = width / 2 if cx is None else cx
        self.cy = height / 2 if cy is None else cy

    def ray_directions(self):
        """Unit rays of every pixel centre in the body frame, (height, width, 3)."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        rays = np.stack([(u - self.cx) / self.fx, (v - self.cy) / self.fy, np.ones_like(u)], axis=-1)
        rot = self.body_T_sensor.rotation.to_matrix()[:3, :3]
        d = rays @ rot.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def spot_cameras():
    """Spot's five body cameras. The front pair is posed like the robot's (crossed: the left
    camera looks right, rolled; the geometry of tests/fixtures/stitch/spot_like); the right
    camera is mounted upside down, so its images come rotated by 180 degrees, as on Spot."""
    def pose(x, y, z, q):
        return SE3Pose(x, y, z, q)
    return [
        FakeCamera("frontleft_fisheye_image", "frontleft_fisheye",
                   pose(0.415, 0.037, -0.023, Quat(0.09925258074949952, 0.7748305722443937, -0.32094533156493416, 0.5355190040294219)),
                   fx=330.1, fy=329.6, cx=318.7, cy=241.3),
        FakeCamera("frontright_fisheye_image", "frontright_fisheye",
                   pose(0.415, -0.037, -0.023, Quat(0.09925258074949955, -0.7748305722443937, -0.32094533156493416, -0.5355190040294219)),
                   fx=331.4, fy=330.9, cx=322.2, cy=238.5),
        FakeCamera("left_fisheye_image", "left_fisheye",
                   pose(-0.16, 0.11, 0.03, quat_from_axes((-1, 0, 0), (0, 0, -1), (0, 1, 0)))),
        FakeCamera("back_fisheye_image", "back_fisheye",
                   pose(-0.42, 0.0, 0.01, quat_from_axes((0, 1, 0), (0, 0, -1), (-1, 0, 0)))),
        FakeCamera("right_fisheye_image", "right_fisheye",
                   pose(-0.16, -0.11, 0.03, quat_from_axes((-1, 0, 0), (0, 0, 1), (0, -1, 0)))),
    ]


class SimImages:
    """Camera images from `lastmeter sim render`: the simulator's four body views of the pose,
    resampled by direction into each fake camera (the cameras' offsets from the body centre
    are ignored, which is fine for a test's pictures)."""

    # The simulator's views (src/sim/render.rs, the scene's default camera): yaw offsets of
    # views 0..3, pitch, intrinsics, size (width x height).
    VIEW_YAW_DEG = (0.0, -90.0, 180.0, 90.0)

    def __init__(self, binary, scene="builtin:default", pitch_deg=-15.0, f=240.0, size=(480, 640)):
        self.binary, self.scene = binary, scene
        self._pitch, self._f, self._size = math.radians(pitch_deg), f, size
        self._tmp = tempfile.mkdtemp(prefix="fake-spot-render-")
        self._lookups = {}

    def close(self):
        shutil.rmtree(self._tmp, ignore_errors=True)

    def _lookup(self, camera):
        """For each pixel of `camera`: the simulator view and pixel that looks the same way."""
        if camera.source in self._lookups:
            return self._lookups[camera.source]
        d = camera.ray_directions()
        w, h = self._size
        best = None
        for view, yaw_deg in enumerate(self.VIEW_YAW_DEG):
            yaw = math.radians(yaw_deg)
            fwd = np.array([math.cos(yaw) * math.cos(self._pitch), math.sin(yaw) * math.cos(self._pitch), math.sin(self._pitch)])
            right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
            down = np.cross(fwd, right)
            z = d @ fwd
            u = self._f * (d @ right) / np.maximum(z, 1e-9) + w / 2
            v = self._f * (d @ down) / np.maximum(z, 1e-9) + h / 2
            if best is None:
                best = (z, np.full(z.shape, view), u, v)
            else:
                take = z > best[0]
                best = (np.where(take, z, best[0]), np.where(take, view, best[1]), np.where(take, u, best[2]), np.where(take, v, best[3]))
        _, view, u, v = best
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        lookup = (view, np.clip(u, 0, w - 1).astype(int), np.clip(v, 0, h - 1).astype(int), inside)
        self._lookups[camera.source] = lookup
        return lookup

    def render(self, pose, cameras):
        from PIL import Image
        out = os.path.join(self._tmp, "views")
        args = [self.binary, "sim", "render", "--scene", self.scene, "--pose",
                f"{pose[0]!r},{pose[1]!r},{math.degrees(pose[2])!r}", "--out", out, "--force"]
        run = subprocess.run(args, capture_output=True, text=True)
        if run.returncode != 0:
            # Outside the simulator's room, say: grey pictures, as a camera facing a wall.
            return {c.source: np.full((c.height, c.width, 3), 128, np.uint8) for c in cameras}
        def load(i):
            with Image.open(os.path.join(out, f"{i}.png")) as image:
                return np.asarray(image.convert("RGB"))
        views = np.stack([load(i) for i in range(4)])
        images = {}
        for camera in cameras:
            view, u, v, inside = self._lookup(camera)
            img = views[view, v, u]
            img[~inside] = 128
            images[camera.source] = img
        return images


class SyntheticImages:
    """Pictures without a renderer: colour bands fixed in the world (so they shift as the
    body turns) with a brightness that falls off with the distance to the world origin."""

    def render(self, pose, cameras):
        images = {}
        for camera in cameras:
            d = camera.ray_directions()
            azimuth = np.arctan2(d[..., 1], d[..., 0]) + pose[2]
            elevation = d[..., 2]
            shade = 1.0 / (1.0 + 0.3 * math.hypot(pose[0], pose[1]))
            r = 127 + 120 * np.sin(4 * azimuth)
            g = 127 + 120 * np.cos(3 * azimuth + 5 * elevation)
            b = 127 + 120 * np.sin(7 * elevation)
            images[camera.source] = (np.stack([r, g, b], -1) * shade).clip(0, 255).astype(np.uint8)
        return images

    def close(self):
        pass


def jpeg(array, quality=90):
    from PIL import Image
    out = io.BytesIO()
    Image.fromarray(array).save(out, format="JPEG", quality=int(quality))
    return out.getvalue()


# ---------------------------------------------------------------------------
# The body
# ---------------------------------------------------------------------------

class Body:
    """The body's pose in odom and its motion: a trajectory to a goal over a short time
    (its end pose is the goal exactly), a constant body-frame velocity until an end time, or
    standing still. Not thread-safe: FakeSpot holds its lock around every call."""

    def __init__(self, pose, speed_m_s=2.0, speed_rad_s=4.0, settle_s=0.05, clock=time.monotonic):
        self._pose = tuple(float(v) for v in pose)
        self._speed, self._speed_rad, self._settle_s, self._clock = speed_m_s, speed_rad_s, settle_s, clock
        self._motion = None  # ("trajectory", start, goal, t0, t1) | ("velocity", start, (vx, vy, w), t0, t_end)
        self._still_since = clock()

    def pose(self):
        self._advance()
        return self._pose

    def _advance(self):
        if self._motion is None:
            return
        now = self._clock()
        kind, start, target, t0, t1 = self._motion
        if kind == "trajectory":
            if now >= t1:
                self._pose, self._motion, self._still_since = target, None, t1
                return
            f = (now - t0) / (t1 - t0)
            dyaw = wrap(target[2] - start[2])
            self._pose = (start[0] + f * (target[0] - start[0]), start[1] + f * (target[1] - start[1]), wrap(start[2] + f * dyaw))
        else:
            t = min(now, t1) - t0
            vx, vy, w = target
            if abs(w) < 1e-12:
                local = (vx * t, vy * t, 0.0)
            else:  # the exact arc of a constant body-frame twist
                s, c = math.sin(w * t), math.cos(w * t)
                local = ((vx * s - vy * (1 - c)) / w, (vx * (1 - c) + vy * s) / w, w * t)
            self._pose = compose(start, local)
            if now >= t1:
                self._motion, self._still_since = None, t1

    def go_to(self, goal):
        self._advance()
        start = self._pose
        duration = max(math.hypot(goal[0] - start[0], goal[1] - start[1]) / self._speed,
                       abs(wrap(goal[2] - start[2])) / self._speed_rad, 0.02)
        now = self._clock()
        self._motion = ("trajectory", start, (goal[0], goal[1], wrap(goal[2])), now, now + duration)

    def drive(self, twist, duration_s):
        self._advance()
        if all(abs(v) < 1e-12 for v in twist) or duration_s <= 0:
            self.halt()
            return
        now = self._clock()
        self._motion = ("velocity", self._pose, tuple(twist), now, now + duration_s)

    def halt(self):
        self._advance()
        if self._motion is not None:
            self._motion, self._still_since = None, self._clock()

    def moving(self):
        self._advance()
        return self._motion is not None

    def settled(self):
        return not self.moving() and self._clock() - self._still_since >= self._settle_s


# ---------------------------------------------------------------------------
# The robot's state, shared by the services
# ---------------------------------------------------------------------------

class FakeSpot:
    """The services, their shared state and the test hooks. `start()` serves on a free
    loopback port; `stop()` ends it. Use as a context manager."""

    def __init__(self, username="user", password="password", start_pose=(0.0, 0.0, 0.0),
                 goal_pose=(1.0, 0.0, 0.0), images=None, vision_T_odom=(0.4, -0.2, math.radians(7.0)),
                 speed_m_s=2.0, speed_rad_s=4.0, settle_s=0.05, jpeg_quality=90, powered_on=False,
                 localized=True, with_goal_waypoint=True):
        self.username, self.password = username, password
        self.lock = threading.RLock()
        self.body = Body(start_pose, speed_m_s, speed_rad_s, settle_s)
        self.vision_T_odom = vision_T_odom
        self.images = images if images is not None else SyntheticImages()
        self.cameras = {c.source: c for c in spot_cameras()}
        self.jpeg_quality = jpeg_quality
        self.token = None
        self.motors_on = powered_on
        self.standing = powered_on
        self.estop_endpoints = {}  # unique_id -> {"endpoint", "level", "last_checkin", "challenge"}
        self.estop_config_id = "config-0"
        self.hardware_estop = False  # press_estop()
        self.estop_reason = None
        self.lease = None  # (lease proto, owner proto)
        self.lease_epoch = uuid.uuid4().hex[:8]
        self.dropped = False
        self.calls_refused_after_drop = 0
        self.commands = []  # (time, kind, details) of each command the fake executed
        self.captures = []  # (time, body pose in odom) of each image request
        self.command_ids = itertools.count(1)
        self.active_command = None  # (id, kind, details)
        self.localized = localized
        self.graph = self._make_graph(goal_pose, with_goal_waypoint)
        self.snapshots = set()
        self.server = None
        self.port = None
        self._certs = None
        self.cert_path = None

    # -- map ------------------------------------------------------------------

    @staticmethod
    def _make_graph(goal_pose, with_goal_waypoint):
        """Two waypoints and an edge; `waypoint_tform_ko` puts each at its odom pose (the fake's
        kinematic-odometry frame is odom), and the anchoring gives the same poses in the seed
        frame."""
        graph = map_pb2.Graph()
        names = [GOAL_WAYPOINT_NAME if with_goal_waypoint else "waypoint_0", "waypoint_1"]
        poses = [tuple(goal_pose), compose(tuple(goal_pose), (-1.5, 0.0, 0.0))]
        for i, (name, pose) in enumerate(zip(names, poses)):
            wp = graph.waypoints.add(id=f"wp-{i}-{uuid.uuid4().hex[:6]}", snapshot_id=f"snapshot-{i}")
            wp.annotations.name = name
            wp.waypoint_tform_ko.CopyFrom(se3(inverse(pose)).to_proto())
            anchor = graph.anchoring.anchors.add(id=wp.id)
            anchor.seed_tform_waypoint.CopyFrom(se3(pose).to_proto())
        edge = graph.edges.add()
        edge.id.from_waypoint, edge.id.to_waypoint = graph.waypoints[0].id, graph.waypoints[1].id
        edge.from_tform_to.CopyFrom(se3(relative(poses[1], poses[0])).to_proto())
        return graph

    def waypoint_pose(self, waypoint_id):
        """A waypoint's pose in odom, or None."""
        for wp in self.graph.waypoints:
            if wp.id == waypoint_id:
                t = SE3Pose.from_proto(wp.waypoint_tform_ko).inverse()
                return (t.x, t.y, t.rotation.to_yaw())
        return None

    def waypoint_id(self, name):
        return next((wp.id for wp in self.graph.waypoints if wp.annotations.name == name), None)

    # -- hooks ----------------------------------------------------------------

    def drop_connection(self):
        """Every later call fails with UNAVAILABLE; the robot goes on as it would without its
        client: a trajectory ends where it was going, and a registered e-stop endpoint that
        stops checking in stops the robot after its timeout."""
        with self.lock:
            self.dropped = True

    def restore_connection(self):
        with self.lock:
            self.dropped = False

    def press_estop(self, reason="an operator's e-stop"):
        """Another e-stop stops the robot: motion halts where it is, motor power is cut, robot
        commands and power-on are refused until `release_estop()`."""
        with self.lock:
            self.hardware_estop = True
            self.estop_reason = reason
            self.update()

    def release_estop(self):
        with self.lock:
            self.hardware_estop = False

    def pose(self):
        with self.lock:
            return self.body.pose()

    def set_pose(self, pose):
        """Places the body (a test's setup; no motion)."""
        with self.lock:
            self.body = Body(pose, self.body._speed, self.body._speed_rad, self.body._settle_s)

    def log(self, kind, **details):
        self.commands.append((time.time(), kind, details))

    # -- state ----------------------------------------------------------------

    def estopped(self):
        """Whether any e-stop stops the robot now: the hook, an endpoint at a stop level, or an
        endpoint whose last valid check-in is older than its timeout."""
        if self.hardware_estop:
            return True
        now = time.monotonic()
        for e in self.estop_endpoints.values():
            timeout = e["endpoint"].timeout.seconds + e["endpoint"].timeout.nanos * 1e-9
            if e["level"] != estop_pb2.ESTOP_LEVEL_NONE or now - e["last_checkin"] > timeout:
                return True
        return False

    def update(self):
        """Applies the e-stop: halts the body and cuts motor power. Called under the lock."""
        if self.estopped() and self.motors_on:
            self.body.halt()
            self.motors_on = self.standing = False
            self.active_command = None
            self.log("estop", reason=self.estop_reason or "e-stop endpoint")

    def lease_ok(self, lease):
        """A LeaseUseResult for a request's lease (the root sequence must be the current one)."""
        result = lease_pb2.LeaseUseResult(status=lease_pb2.LeaseUseResult.STATUS_OK)
        if lease is not None and lease.resource:
            result.attempted_lease.CopyFrom(lease)
        if self.lease is None:
            result.status = lease_pb2.LeaseUseResult.STATUS_UNMANAGED
        elif lease is None or not lease.sequence:
            result.status = lease_pb2.LeaseUseResult.STATUS_INVALID_LEASE
        elif lease.epoch != self.lease[0].epoch or lease.sequence[0] < self.lease[0].sequence[0]:
            result.status = lease_pb2.LeaseUseResult.STATUS_OLDER
        if result.status != lease_pb2.LeaseUseResult.STATUS_OK and self.lease is not None:
            result.latest_known_lease.CopyFrom(self.lease[0])
            result.owner.CopyFrom(self.lease[1])
        return result

    def odom_T_body(self):
        return self.body.pose()

    def snapshot(self, extra=None):
        """A frame tree rooted at the body: odom and vision as children (as on Spot), plus
        `extra` (frame name -> body_T_frame SE3Pose)."""
        tree = geometry_pb2.FrameTreeSnapshot()
        odom_T_body = self.odom_T_body()
        vision_T_body = compose(self.vision_T_odom, odom_T_body)
        edges = {BODY_FRAME_NAME: ("", SE3Pose(0, 0, 0, Quat())),
                 ODOM_FRAME_NAME: (BODY_FRAME_NAME, se3(inverse(odom_T_body))),
                 VISION_FRAME_NAME: (BODY_FRAME_NAME, se3(inverse(vision_T_body)))}
        for name, pose in (extra or {}).items():
            edges[name] = (BODY_FRAME_NAME, pose)
        for name, (parent, pose) in edges.items():
            edge = tree.child_to_parent_edge_map[name]
            edge.parent_frame_name = parent
            edge.parent_tform_child.CopyFrom(pose.to_proto())
        return tree

    # -- server ---------------------------------------------------------------

    def start(self):
        self._certs = tempfile.mkdtemp(prefix="fake-spot-tls-")
        key, cert = make_certificate(self._certs)
        self.cert_path = cert
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=16), interceptors=[Gate(self)])
        for servicer in (RobotIdService(self), AuthService(self), TimeSyncService(self), DirectoryService(self),
                         LeaseService(self), EstopService(self), PowerService(self), RobotStateService(self),
                         RobotCommandService(self), ImageService(self), GraphNavService(self)):
            servicer.ADD(servicer, self.server)
        with open(key, "rb") as k, open(cert, "rb") as c:
            credentials = grpc.ssl_server_credentials([(k.read(), c.read())])
        self.port = self.server.add_secure_port("127.0.0.1:0", credentials)
        self.server.start()
        return self

    def stop(self):
        if self.server is not None:
            self.server.stop(grace=0.5).wait()
            self.server = None
        self.images.close()
        if self._certs:
            shutil.rmtree(self._certs, ignore_errors=True)
            self._certs = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def make_certificate(directory):
    """A self-signed certificate for every `*.spot.robot` authority (the names the SDK sets as
    the TLS target name), with the `openssl` command. Returns (key path, cert path)."""
    key, cert = os.path.join(directory, "key.pem"), os.path.join(directory, "cert.pem")
    names = sorted({"spot.robot", "*.spot.robot"} | {a for _, a in SERVICES.values()})
    args = ["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
            "-keyout", key, "-out", cert, "-days", "2", "-subj", "/CN=spot.robot",
            "-addext", "subjectAltName=" + ",".join(f"DNS:{n}" for n in names),
            "-addext", "basicConstraints=critical,CA:TRUE"]
    try:
        run = subprocess.run(args, capture_output=True, text=True)
    except FileNotFoundError:
        raise RuntimeError("fake Spot: the openssl command is needed to make its loopback TLS certificate") from None
    if run.returncode != 0:
        raise RuntimeError(f"fake Spot: openssl could not make a certificate: {run.stderr.strip()[-300:]}")
    return key, cert


class Gate(grpc.ServerInterceptor):
    """Refuses calls without the user token, and every call after `drop_connection()`."""

    def __init__(self, spot):
        self.spot = spot

    def intercept_service(self, continuation, details):
        handler = continuation(details)
        if handler is None:
            return None
        service = details.method.split("/")[1]
        if self.spot.dropped:
            with self.spot.lock:
                self.spot.calls_refused_after_drop += 1
            return _refusal(handler, grpc.StatusCode.UNAVAILABLE, "connection dropped (fake Spot)")
        if service not in OPEN_SERVICES:
            metadata = dict(details.invocation_metadata or ())
            if self.spot.token is None or metadata.get("authorization") != f"Bearer {self.spot.token}":
                return _refusal(handler, grpc.StatusCode.UNAUTHENTICATED, "no valid user token")
        return handler


def _refusal(handler, code, message):
    def refuse(request, context):
        context.abort(code, message)
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(refuse)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(refuse)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(refuse)
    return grpc.unary_unary_rpc_method_handler(refuse)


# ---------------------------------------------------------------------------
# The services (each the SDK's generated servicer base class)
# ---------------------------------------------------------------------------

def respond(response, request, received=None):
    """Fills a response header as Spot does: the request's header echoed, timestamps, CODE_OK."""
    header = response.header
    if request is not None and request.HasField("header"):
        header.request_header.CopyFrom(request.header)
    header.request_received_timestamp.CopyFrom(received or now_timestamp())
    header.response_timestamp.CopyFrom(now_timestamp())
    header.error.code = header_pb2.CommonError.CODE_OK
    return response


class OnSpot:
    """A fake service's link to the fake Spot whose state it serves."""

    def __init__(self, spot):
        self.spot = spot


class RobotIdService(OnSpot, robot_id_service_pb2_grpc.RobotIdServiceServicer):
    ADD = staticmethod(robot_id_service_pb2_grpc.add_RobotIdServiceServicer_to_server)

    def GetRobotId(self, request, context):
        response = robot_id_pb2.RobotIdResponse()
        response.robot_id.serial_number = "fake-spot-0001"
        response.robot_id.species = "spot"
        response.robot_id.nickname = "fake-spot"
        response.robot_id.software_release.version.major_version = 5
        return respond(response, request)


class AuthService(OnSpot, auth_service_pb2_grpc.AuthServiceServicer):
    ADD = staticmethod(auth_service_pb2_grpc.add_AuthServiceServicer_to_server)

    def GetAuthToken(self, request, context):
        response = auth_pb2.GetAuthTokenResponse()
        with self.spot.lock:
            if request.token and request.token == self.spot.token:
                response.status, response.token = response.STATUS_OK, self.spot.token
            elif request.username == self.spot.username and request.password == self.spot.password:
                self.spot.token = self.spot.token or uuid.uuid4().hex
                response.status, response.token = response.STATUS_OK, self.spot.token
            else:
                response.status = response.STATUS_INVALID_LOGIN
        return respond(response, request)


class TimeSyncService(OnSpot, time_sync_service_pb2_grpc.TimeSyncServiceServicer):
    """The robot's clock is this machine's: the estimate is a zero skew."""
    ADD = staticmethod(time_sync_service_pb2_grpc.add_TimeSyncServiceServicer_to_server)

    def TimeSyncUpdate(self, request, context):
        received = now_timestamp()
        response = time_sync_pb2.TimeSyncUpdateResponse(clock_identifier=request.clock_identifier or uuid.uuid4().hex)
        response.state.status = time_sync_pb2.TimeSyncState.STATUS_OK
        response.state.best_estimate.clock_skew.FromNanoseconds(0)
        response.state.best_estimate.round_trip_time.FromMilliseconds(1)
        response.state.measurement_time.CopyFrom(received)
        return respond(response, request, received)


class DirectoryService(OnSpot, directory_service_pb2_grpc.DirectoryServiceServicer):
    ADD = staticmethod(directory_service_pb2_grpc.add_DirectoryServiceServicer_to_server)

    @staticmethod
    def entry(name):
        kind, authority = SERVICES[name]
        return directory_pb2.ServiceEntry(name=name, type=kind, authority=authority, user_token_required=True)

    def ListServiceEntries(self, request, context):
        response = directory_pb2.ListServiceEntriesResponse()
        response.service_entries.extend(self.entry(name) for name in SERVICES)
        return respond(response, request)

    def GetServiceEntry(self, request, context):
        response = directory_pb2.GetServiceEntryResponse()
        if request.service_name in SERVICES:
            response.status = response.STATUS_OK
            response.service_entry.CopyFrom(self.entry(request.service_name))
        else:
            response.status = response.STATUS_NONEXISTENT_SERVICE
        return respond(response, request)


class LeaseService(OnSpot, lease_service_pb2_grpc.LeaseServiceServicer):
    """One resource, "body"; acquire fails while someone holds it, take always succeeds."""
    ADD = staticmethod(lease_service_pb2_grpc.add_LeaseServiceServicer_to_server)

    def __init__(self, spot):
        super().__init__(spot)
        self._sequence = 0

    def _grant(self, request, response):
        """A new lease for the requester, held by the fake Spot and put into `response`."""
        self._sequence += 1
        lease = lease_pb2.Lease(resource="body", epoch=self.spot.lease_epoch, sequence=[self._sequence])
        owner = lease_pb2.LeaseOwner(client_name=request.header.client_name, user_name=self.spot.username)
        self.spot.lease = (lease, owner)
        response.status = response.STATUS_OK
        response.lease.CopyFrom(lease)
        response.lease_owner.CopyFrom(owner)

    def AcquireLease(self, request, context):
        response = lease_pb2.AcquireLeaseResponse()
        with self.spot.lock:
            if request.resource != "body":
                response.status = response.STATUS_INVALID_RESOURCE
            elif self.spot.lease is not None and self.spot.lease[1].client_name != request.header.client_name:
                response.status = response.STATUS_RESOURCE_ALREADY_CLAIMED
                response.lease_owner.CopyFrom(self.spot.lease[1])
            else:
                self._grant(request, response)
        return respond(response, request)

    def TakeLease(self, request, context):
        response = lease_pb2.TakeLeaseResponse()
        with self.spot.lock:
            if request.resource != "body":
                response.status = response.STATUS_INVALID_RESOURCE
            else:
                self._grant(request, response)
        return respond(response, request)

    def ReturnLease(self, request, context):
        response = lease_pb2.ReturnLeaseResponse()
        with self.spot.lock:
            if self.spot.lease is not None and self.spot.lease_ok(request.lease).status == lease_pb2.LeaseUseResult.STATUS_OK:
                self.spot.lease = None
                response.status = response.STATUS_OK
            else:
                response.status = response.STATUS_NOT_ACTIVE_LEASE
        return respond(response, request)

    def RetainLease(self, request, context):
        response = lease_pb2.RetainLeaseResponse()
        with self.spot.lock:
            response.lease_use_result.CopyFrom(self.spot.lease_ok(request.lease))
        return respond(response, request)

    def ListLeases(self, request, context):
        response = lease_pb2.ListLeasesResponse()
        with self.spot.lock:
            resource = response.resources.add(resource="body")
            if self.spot.lease is not None:
                resource.lease.CopyFrom(self.spot.lease[0])
                resource.lease_owner.CopyFrom(self.spot.lease[1])
        response.resource_tree.resource = "body"
        return respond(response, request)


class EstopService(OnSpot, estop_service_pb2_grpc.EstopServiceServicer):
    """Software e-stop endpoints with challenge/response check-ins and timeouts."""
    ADD = staticmethod(estop_service_pb2_grpc.add_EstopServiceServicer_to_server)

    def _config(self):
        config = estop_pb2.EstopConfig(unique_id=self.spot.estop_config_id)
        config.endpoints.extend(e["endpoint"] for e in self.spot.estop_endpoints.values())
        return config

    def GetEstopConfig(self, request, context):
        response = estop_pb2.GetEstopConfigResponse()
        with self.spot.lock:
            response.active_config.CopyFrom(self._config())
        return respond(response, request)

    def SetEstopConfig(self, request, context):
        response = estop_pb2.SetEstopConfigResponse()
        with self.spot.lock:
            if request.target_config_id != self.spot.estop_config_id:
                response.status = response.STATUS_INVALID_ID
            elif self.spot.motors_on:
                response.status = response.STATUS_MOTORS_ON
            else:
                self.spot.estop_config_id = f"config-{uuid.uuid4().hex[:6]}"
                self.spot.estop_endpoints = {}
                for endpoint in request.config.endpoints:
                    e = estop_pb2.EstopEndpoint()
                    e.CopyFrom(endpoint)
                    e.unique_id = uuid.uuid4().hex[:8]
                    # Configured but not registered: it has never checked in, so it stops the robot.
                    self.spot.estop_endpoints[e.unique_id] = {"endpoint": e, "level": estop_pb2.ESTOP_LEVEL_CUT,
                                                              "last_checkin": 0.0, "challenge": None}
                response.status = response.STATUS_SUCCESS
            response.active_config.CopyFrom(self._config())
        return respond(response, request)

    def RegisterEstopEndpoint(self, request, context):
        response = estop_pb2.RegisterEstopEndpointResponse()
        response.request.CopyFrom(request)
        with self.spot.lock:
            if request.target_config_id != self.spot.estop_config_id:
                response.status = response.STATUS_CONFIG_MISMATCH
            else:
                # The configuration's slot this endpoint takes: named by unique id, else by role.
                ids = (request.target_endpoint.unique_id, request.new_endpoint.unique_id)
                slot = next((u for u in ids if u and u in self.spot.estop_endpoints), None)
                if slot is None:
                    slot = next((u for u, e in self.spot.estop_endpoints.items()
                                 if e["endpoint"].role == request.target_endpoint.role), None)
                if slot is not None:
                    del self.spot.estop_endpoints[slot]
                e = estop_pb2.EstopEndpoint()
                e.CopyFrom(request.new_endpoint)
                e.unique_id = slot or uuid.uuid4().hex[:8]
                self.spot.estop_endpoints[e.unique_id] = {"endpoint": e, "level": estop_pb2.ESTOP_LEVEL_CUT,
                                                          "last_checkin": time.monotonic(), "challenge": None}
                response.new_endpoint.CopyFrom(e)
                response.status = response.STATUS_SUCCESS
        return respond(response, request)

    def DeregisterEstopEndpoint(self, request, context):
        response = estop_pb2.DeregisterEstopEndpointResponse()
        response.request.CopyFrom(request)
        with self.spot.lock:
            if self.spot.motors_on:
                response.status = response.STATUS_MOTORS_ON
            elif self.spot.estop_endpoints.pop(request.target_endpoint.unique_id, None) is None:
                response.status = response.STATUS_ENDPOINT_MISMATCH
            else:
                response.status = response.STATUS_SUCCESS
        return respond(response, request)

    def EstopCheckIn(self, request, context):
        response = estop_pb2.EstopCheckInResponse()
        response.request.CopyFrom(request)
        with self.spot.lock:
            e = self.spot.estop_endpoints.get(request.endpoint.unique_id)
            if e is None:
                response.status = response.STATUS_ENDPOINT_UNKNOWN
                return respond(response, request)
            expected = None if e["challenge"] is None else (~e["challenge"]) & 0xFFFFFFFFFFFFFFFF
            e["challenge"] = int.from_bytes(os.urandom(8), "little")
            response.challenge = e["challenge"]
            if expected is None or request.response != expected:
                response.status = response.STATUS_INCORRECT_CHALLENGE_RESPONSE
            else:
                e["level"] = request.stop_level
                e["last_checkin"] = time.monotonic()
                response.status = response.STATUS_OK
                if request.stop_level != estop_pb2.ESTOP_LEVEL_NONE:
                    self.spot.estop_reason = f"e-stop endpoint {e['endpoint'].name!r}"
            self.spot.update()
        return respond(response, request)

    def GetEstopSystemStatus(self, request, context):
        response = estop_pb2.GetEstopSystemStatusResponse()
        with self.spot.lock:
            response.status.stop_level = estop_pb2.ESTOP_LEVEL_CUT if self.spot.estopped() else estop_pb2.ESTOP_LEVEL_NONE
            for e in self.spot.estop_endpoints.values():
                response.status.endpoints.add(endpoint=e["endpoint"], stop_level=e["level"])
        return respond(response, request)


class PowerService(OnSpot, power_service_pb2_grpc.PowerServiceServicer):
    """Motor power: on (refused while e-stopped) and off, both immediate."""
    ADD = staticmethod(power_service_pb2_grpc.add_PowerServiceServicer_to_server)

    def PowerCommand(self, request, context):
        response = power_pb2.PowerCommandResponse(power_command_id=next(self.spot.command_ids))
        with self.spot.lock:
            self.spot.update()
            response.lease_use_result.CopyFrom(self.spot.lease_ok(request.lease))
            if response.lease_use_result.status != lease_pb2.LeaseUseResult.STATUS_OK:
                response.status = power_pb2.STATUS_UNKNOWN
            elif request.request == power_pb2.PowerCommandRequest.REQUEST_ON_MOTORS:
                if self.spot.estopped():
                    response.status = power_pb2.STATUS_ESTOPPED
                else:
                    self.spot.motors_on = True
                    self.spot.log("power_on")
                    response.status = power_pb2.STATUS_SUCCESS
            elif request.request == power_pb2.PowerCommandRequest.REQUEST_OFF_MOTORS:
                self.spot.body.halt()
                self.spot.motors_on = self.spot.standing = False
                self.spot.log("power_off")
                response.status = power_pb2.STATUS_SUCCESS
            else:
                response.status = power_pb2.STATUS_INTERNAL_ERROR
        return respond(response, request)

    def PowerCommandFeedback(self, request, context):
        response = power_pb2.PowerCommandFeedbackResponse(status=power_pb2.STATUS_SUCCESS)
        return respond(response, request)


class RobotStateService(OnSpot, robot_state_service_pb2_grpc.RobotStateServiceServicer):
    ADD = staticmethod(robot_state_service_pb2_grpc.add_RobotStateServiceServicer_to_server)

    def GetRobotState(self, request, context):
        response = robot_state_pb2.RobotStateResponse()
        state = response.robot_state
        with self.spot.lock:
            self.spot.update()
            power = robot_state_pb2.PowerState
            state.power_state.motor_power_state = power.STATE_ON if self.spot.motors_on else power.STATE_OFF
            state.power_state.timestamp.CopyFrom(now_timestamp())
            estop = state.estop_states.add(name="fake_estop", type=robot_state_pb2.EStopState.TYPE_SOFTWARE)
            if self.spot.estopped():
                estop.state = robot_state_pb2.EStopState.STATE_ESTOPPED
                estop.state_description = self.spot.estop_reason or "stopped by an e-stop endpoint"
            else:
                estop.state = robot_state_pb2.EStopState.STATE_NOT_ESTOPPED
            state.kinematic_state.acquisition_timestamp.CopyFrom(now_timestamp())
            state.kinematic_state.transforms_snapshot.CopyFrom(self.spot.snapshot())
        return respond(response, request)


class RobotCommandService(OnSpot, robot_command_service_pb2_grpc.RobotCommandServiceServicer):
    """Stand, sit, safe power-off, SE2 trajectories (to a point) and SE2 velocities."""
    ADD = staticmethod(robot_command_service_pb2_grpc.add_RobotCommandServiceServicer_to_server)

    def RobotCommand(self, request, context):
        response = robot_command_pb2.RobotCommandResponse()
        spot = self.spot
        with spot.lock:
            spot.update()
            response.lease_use_result.CopyFrom(spot.lease_ok(request.lease))
            if response.lease_use_result.status != lease_pb2.LeaseUseResult.STATUS_OK:
                response.status = response.STATUS_UNKNOWN
                response.message = "lease"
                return respond(response, request)
            command = request.command
            if command.HasField("full_body_command"):
                if command.full_body_command.HasField("safe_power_off_request"):
                    spot.body.halt()
                    spot.motors_on = spot.standing = False
                    response.status = response.STATUS_OK
                    response.robot_command_id = self._start(("safe_power_off", {}))
                else:
                    response.status = response.STATUS_UNSUPPORTED
                return respond(response, request)
            if not spot.motors_on:
                response.status = response.STATUS_NOT_POWERED_ON
                response.message = "motor power is off" + (" (e-stopped)" if spot.estopped() else "")
                return respond(response, request)
            mobility = command.synchronized_command.mobility_command
            if mobility.HasField("stand_request"):
                spot.body.halt()
                spot.standing = True
                response.robot_command_id = self._start(("stand", {}))
            elif mobility.HasField("sit_request"):
                spot.body.halt()
                spot.standing = False
                response.robot_command_id = self._start(("sit", {}))
            elif mobility.HasField("se2_trajectory_request"):
                req = mobility.se2_trajectory_request
                if not req.trajectory.points:
                    response.status = response.STATUS_INVALID_REQUEST
                    return respond(response, request)
                p = req.trajectory.points[-1].pose
                goal = (p.position.x, p.position.y, p.angle)
                if req.se2_frame_name == VISION_FRAME_NAME:
                    goal = compose(inverse(spot.vision_T_odom), goal)
                elif req.se2_frame_name != ODOM_FRAME_NAME:
                    response.status = response.STATUS_UNKNOWN_FRAME
                    return respond(response, request)
                spot.standing = True
                spot.body.go_to(goal)
                response.robot_command_id = self._start(("trajectory", {"goal_odom": goal, "frame": req.se2_frame_name}))
            elif mobility.HasField("se2_velocity_request"):
                req = mobility.se2_velocity_request
                v = req.velocity
                end = req.end_time.ToNanoseconds() * 1e-9 if req.HasField("end_time") else time.time() + 1.0
                twist = (v.linear.x, v.linear.y, v.angular)
                spot.standing = True
                spot.body.drive(twist, end - time.time())
                response.robot_command_id = self._start(("velocity", {"twist": twist}))
            else:
                response.status = response.STATUS_UNSUPPORTED
                return respond(response, request)
            response.status = response.STATUS_OK
        return respond(response, request)

    def _start(self, command):
        command_id = next(self.spot.command_ids)
        kind, details = command
        self.spot.active_command = (command_id, kind, details, time.time())
        self.spot.log(kind, command_id=command_id, **details)
        return command_id

    def RobotCommandFeedback(self, request, context):
        response = robot_command_pb2.RobotCommandFeedbackResponse()
        spot = self.spot
        rcfs = basic_command_pb2.RobotCommandFeedbackStatus
        with spot.lock:
            spot.update()
            mobility = response.feedback.synchronized_feedback.mobility_command_feedback
            active = spot.active_command
            if active is None or active[0] != request.robot_command_id:
                # Replaced by a newer command, or cut by the e-stop.
                mobility.status = rcfs.STATUS_COMMAND_OVERRIDDEN
                return respond(response, request)
            _, kind, details, _ = active
            mobility.status = rcfs.STATUS_PROCESSING
            if kind == "stand":
                mobility.stand_feedback.status = basic_command_pb2.StandCommand.Feedback.STATUS_IS_STANDING
                mobility.stand_feedback.standing_state = basic_command_pb2.StandCommand.Feedback.STANDING_CONTROLLED
            elif kind == "sit":
                mobility.sit_feedback.status = basic_command_pb2.SitCommand.Feedback.STATUS_IS_SITTING
            elif kind == "trajectory":
                fb = mobility.se2_trajectory_feedback
                if spot.body.moving():
                    fb.status, fb.body_movement_status = fb.STATUS_GOING_TO_GOAL, fb.BODY_STATUS_MOVING
                else:
                    fb.status = fb.STATUS_AT_GOAL
                    fb.body_movement_status = fb.BODY_STATUS_SETTLED if spot.body.settled() else fb.BODY_STATUS_MOVING
                fb.final_goal_status = fb.FINAL_GOAL_STATUS_ACHIEVABLE
            elif kind == "velocity":
                if not spot.body.moving() and details["twist"] != (0.0, 0.0, 0.0):
                    mobility.status = rcfs.STATUS_COMMAND_TIMED_OUT
            elif kind == "safe_power_off":
                response.feedback.synchronized_feedback.Clear()
                response.feedback.full_body_feedback.status = rcfs.STATUS_PROCESSING
                response.feedback.full_body_feedback.safe_power_off_feedback.status = \
                    basic_command_pb2.SafePowerOffCommand.Feedback.STATUS_POWERED_OFF
        return respond(response, request)

    def ClearBehaviorFault(self, request, context):
        response = robot_command_pb2.ClearBehaviorFaultResponse(status=robot_command_pb2.ClearBehaviorFaultResponse.STATUS_CLEARED)
        return respond(response, request)


class ImageService(OnSpot, image_service_pb2_grpc.ImageServiceServicer):
    """The five fisheye cameras: pinhole intrinsics, JPEG (or RAW RGB) images of the current pose."""
    ADD = staticmethod(image_service_pb2_grpc.add_ImageServiceServicer_to_server)

    def _source(self, camera):
        source = image_pb2.ImageSource(name=camera.source, cols=camera.width, rows=camera.height,
                                       image_type=image_pb2.ImageSource.IMAGE_TYPE_VISUAL)
        intrinsics = source.pinhole.intrinsics
        intrinsics.focal_length.x, intrinsics.focal_length.y = camera.fx, camera.fy
        intrinsics.principal_point.x, intrinsics.principal_point.y = camera.cx, camera.cy
        source.pixel_formats.append(image_pb2.Image.PIXEL_FORMAT_RGB_U8)
        source.image_formats.extend([image_pb2.Image.FORMAT_JPEG, image_pb2.Image.FORMAT_RAW])
        return source

    def ListImageSources(self, request, context):
        response = image_pb2.ListImageSourcesResponse()
        response.image_sources.extend(self._source(c) for c in self.spot.cameras.values())
        return respond(response, request)

    def GetImage(self, request, context):
        response = image_pb2.GetImageResponse()
        spot = self.spot
        with spot.lock:
            pose = spot.body.pose()
            snapshot_extra = {c.frame: c.body_T_sensor for c in spot.cameras.values()}
            snapshot = spot.snapshot(snapshot_extra)
            spot.captures.append((time.time(), pose))
        wanted = [r for r in request.image_requests]
        cameras = [spot.cameras[r.image_source_name] for r in wanted if r.image_source_name in spot.cameras]
        pictures = spot.images.render(pose, cameras) if cameras else {}
        for r in wanted:
            item = response.image_responses.add()
            camera = spot.cameras.get(r.image_source_name)
            if camera is None:
                item.status = image_pb2.ImageResponse.STATUS_UNKNOWN_CAMERA
                item.source.name = r.image_source_name
                continue
            item.source.CopyFrom(self._source(camera))
            shot = item.shot
            shot.acquisition_time.CopyFrom(now_timestamp())
            shot.frame_name_image_sensor = camera.frame
            shot.transforms_snapshot.CopyFrom(snapshot)
            shot.image.cols, shot.image.rows = camera.width, camera.height
            shot.image.pixel_format = image_pb2.Image.PIXEL_FORMAT_RGB_U8
            if r.image_format == image_pb2.Image.FORMAT_RAW:
                shot.image.format = image_pb2.Image.FORMAT_RAW
                shot.image.data = pictures[camera.source].tobytes()
            else:
                shot.image.format = image_pb2.Image.FORMAT_JPEG
                shot.image.data = jpeg(pictures[camera.source], r.quality_percent or spot.jpeg_quality)
            item.status = image_pb2.ImageResponse.STATUS_OK
        return respond(response, request)


class GraphNavService(OnSpot, graph_nav_service_pb2_grpc.GraphNavServiceServicer):
    """A map held in memory: upload / download / clear, localisation (relative to the nearest
    waypoint, or to the one a request names), and navigate_to a waypoint with an offset."""
    ADD = staticmethod(graph_nav_service_pb2_grpc.add_GraphNavServiceServicer_to_server)

    def __init__(self, spot):
        super().__init__(spot)
        self._navigation = None  # (command id, goal in odom) of the last navigate_to

    def GetLocalizationState(self, request, context):
        response = graph_nav_pb2.GetLocalizationStateResponse()
        spot = self.spot
        with spot.lock:
            body = spot.body.pose()
            response.robot_kinematics.transforms_snapshot.CopyFrom(spot.snapshot())
            if not spot.localized or not spot.graph.waypoints:
                return respond(response, request)
            waypoints = {wp.id: spot.waypoint_pose(wp.id) for wp in spot.graph.waypoints}
            if request.waypoint_id and request.waypoint_id in waypoints:
                wp_id = request.waypoint_id
            else:
                wp_id = min(waypoints, key=lambda w: math.hypot(waypoints[w][0] - body[0], waypoints[w][1] - body[1]))
            loc = response.localization
            loc.waypoint_id = wp_id
            loc.waypoint_tform_body.CopyFrom(se3(relative(body, waypoints[wp_id])).to_proto())
            loc.seed_tform_body.CopyFrom(se3(body).to_proto())
            loc.timestamp.CopyFrom(now_timestamp())
        return respond(response, request)

    def SetLocalization(self, request, context):
        """Fiducial or initial-guess localisation: the fake always knows where it is."""
        response = graph_nav_pb2.SetLocalizationResponse()
        with self.spot.lock:
            if not self.spot.graph.waypoints:
                response.status = response.STATUS_NO_MAP_LOADED
            else:
                self.spot.localized = True
                response.status = response.STATUS_OK
        return respond(response, request)

    def NavigateTo(self, request, context):
        response = graph_nav_pb2.NavigateToResponse()
        spot = self.spot
        with spot.lock:
            spot.update()
            leases = list(request.leases)
            result = spot.lease_ok(leases[0] if leases else None)
            response.lease_use_results.append(result)
            if result.status != lease_pb2.LeaseUseResult.STATUS_OK:
                response.status = response.STATUS_UNKNOWN
                return respond(response, request)
            target = spot.waypoint_pose(request.destination_waypoint_id)
            if target is None:
                response.status = response.STATUS_UNKNOWN_WAYPOINT
                return respond(response, request)
            if not spot.localized:
                response.status = response.STATUS_NOT_LOCALIZED_TO_MAP
                return respond(response, request)
            if not spot.motors_on:
                response.status = response.STATUS_ROBOT_IMPAIRED
                return respond(response, request)
            offset = request.destination_waypoint_tform_body_goal
            goal = compose(target, (offset.position.x, offset.position.y, offset.angle))
            if self._navigation is not None and request.command_id == self._navigation[0]:
                command_id = request.command_id  # the same navigation, kept alive
            else:
                command_id = next(spot.command_ids)
                spot.body.go_to(goal)
                spot.standing = True
                spot.active_command = (command_id, "navigate_to", {"goal_odom": goal}, time.time())
                spot.log("navigate_to", command_id=command_id, goal_odom=goal)
            self._navigation = (command_id, goal)
            response.command_id = command_id
            response.status = response.STATUS_OK
        return respond(response, request)

    def NavigationFeedback(self, request, context):
        response = graph_nav_pb2.NavigationFeedbackResponse()
        spot = self.spot
        with spot.lock:
            spot.update()
            response.command_id = request.command_id
            active = spot.active_command
            if spot.estopped() or not spot.motors_on:
                response.status = response.STATUS_ROBOT_IMPAIRED
            elif active is None or active[0] != request.command_id:
                response.status = response.STATUS_COMMAND_OVERRIDDEN
            elif spot.body.settled():
                response.status = response.STATUS_REACHED_GOAL
                response.body_movement_status = basic_command_pb2.SE2TrajectoryCommand.Feedback.BODY_STATUS_SETTLED
            else:
                response.status = response.STATUS_FOLLOWING_ROUTE
        return respond(response, request)

    def ClearGraph(self, request, context):
        response = graph_nav_pb2.ClearGraphResponse(status=graph_nav_pb2.ClearGraphResponse.STATUS_OK)
        with self.spot.lock:
            self.spot.graph = map_pb2.Graph()
            self.spot.snapshots = set()
            self.spot.localized = False
        return respond(response, request)

    def UploadGraph(self, request, context):
        response = graph_nav_pb2.UploadGraphResponse(status=graph_nav_pb2.UploadGraphResponse.STATUS_OK)
        with self.spot.lock:
            self.spot.graph = map_pb2.Graph()
            self.spot.graph.CopyFrom(request.graph)
            for wp in request.graph.waypoints:
                (response.loaded_waypoint_snapshot_ids if wp.snapshot_id in self.spot.snapshots
                 else response.unknown_waypoint_snapshot_ids).append(wp.snapshot_id)
        return respond(response, request)

    def UploadGraphStreaming(self, request_iterator, context):
        """The SDK's streamed upload: an UploadGraphRequest cut into chunks."""
        request = graph_nav_pb2.UploadGraphRequest()
        request.ParseFromString(b"".join(chunk.chunk.data for chunk in request_iterator))
        return self.UploadGraph(request, context)

    def UploadWaypointSnapshot(self, request_iterator, context):
        response = graph_nav_pb2.UploadWaypointSnapshotResponse()
        first = None
        data = b""
        for chunk in request_iterator:
            first = first or chunk
            data += chunk.chunk.data
        snapshot = map_pb2.WaypointSnapshot()
        snapshot.ParseFromString(data)
        with self.spot.lock:
            self.spot.snapshots.add(snapshot.id)
        return respond(response, first)

    def UploadEdgeSnapshot(self, request_iterator, context):
        response = graph_nav_pb2.UploadEdgeSnapshotResponse()
        first = None
        for chunk in request_iterator:
            first = first or chunk
        return respond(response, first)

    def DownloadGraphStreaming(self, request, context):
        with self.spot.lock:
            # The SDK joins the chunks and parses them as one DownloadGraphResponse.
            data = graph_nav_pb2.DownloadGraphResponse(graph=self.spot.graph).SerializeToString()
        for i in range(0, max(len(data), 1), 4096):  # small chunks, so that the SDK joins several
            response = graph_nav_pb2.DownloadGraphStreamingResponse()
            response.chunk.total_size = len(data)
            response.chunk.data = data[i:i + 4096]
            yield respond(response, request)

    def DownloadGraph(self, request, context):
        response = graph_nav_pb2.DownloadGraphResponse()
        with self.spot.lock:
            response.graph.CopyFrom(self.spot.graph)
        return respond(response, request)


def main(argv=None):
    ap = argparse.ArgumentParser(description="Serves a fake Spot on 127.0.0.1 until interrupted.")
    ap.add_argument("--lastmeter", metavar="BIN", help="render the cameras with `BIN sim render` (default: synthetic pictures)")
    ap.add_argument("--scene", default="builtin:default", help="the simulator scene (with --lastmeter)")
    ap.add_argument("--pose", default="-1.5,0.3,20", metavar="X,Y,YAW_DEG", help="the body's start pose in odom")
    ap.add_argument("--goal", default="-1,0,0", metavar="X,Y,YAW_DEG", help="the Goal_Pose waypoint in odom")
    ap.add_argument("--user", default="user")
    ap.add_argument("--password", default="password")
    args = ap.parse_args(argv)

    def pose(text):
        x, y, yaw = (float(v) for v in text.split(","))
        return (x, y, math.radians(yaw))

    def interrupted(*_):
        raise KeyboardInterrupt  # SIGTERM too: the certificate and render directories are removed

    signal.signal(signal.SIGTERM, interrupted)
    images = SimImages(args.lastmeter, args.scene) if args.lastmeter else SyntheticImages()
    with FakeSpot(args.user, args.password, start_pose=pose(args.pose), goal_pose=pose(args.goal), images=images,
                  speed_m_s=0.5, speed_rad_s=1.0, settle_s=0.3) as spot:
        print(json.dumps({"host": "127.0.0.1", "port": spot.port, "cert": spot.cert_path,
                          "user": spot.username, "password": spot.password}), flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
