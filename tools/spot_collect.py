#!/usr/bin/env python3
"""Collects expert demonstrations on a Spot, in the reference's dataset layout.

The reference's procedure (`experiment/trajectory_collector.py`): for each start of a list,
GraphNav takes the robot to that pose relative to the waypoint named `Goal_Pose`; then, per
step, the collector records the cameras, labels the step with the expert's action computed
from the GraphNav pose error relative to `Goal_Pose`, and executes it (0.2 m / 0.2 rad
body-frame displacements), until the label is the stop (1, 1, 1), which is recorded too.

The expert (the same as `lastmeter sim collect`'s, src/sim/expert.rs): with (x, y, yaw) the
body's pose in the goal waypoint's frame, e_x = cos(yaw) x + sin(yaw) y,
e_y = -sin(yaw) x + cos(yaw) y, e_yaw = yaw; per axis class 0 (move negative) when e > 0.1,
2 (move positive) when e < -0.1, else 1 (metres, radians).

Starts: the paper's 715 training starts in the simulator's order (radius, approach angle,
heading: `x = -r cos(angle)`, `y = r sin(angle)`, `yaw = heading` in the goal frame),
`--subset N` of them spread as `sim collect --subset N` spreads them, or `--starts R:A:H;...`.

    ~/.venvs/lastmeter-spot/bin/python tools/spot_collect.py --robot HOST [--user U --password P] \\
        --out DATASET --prompt chair [--subset N | --starts 'R:A:H;...'] [--graph MAP_DIR] \\
        [--lastmeter BIN]

DATASET (what `lastmeter extract` reads, docs/TRAINING.md):

    target_object.txt                  the prompt
    Goal_Images/cameras/               the five cameras at the goal (a capture directory)
    NNN/SS/cameras/                    trajectory NNN, step SS: the five cameras
    NNN/actions.csv                    one "a_x a_y a_theta" line per step (written last)
    Goal_Images/{0..3}.jpg, NNN/SS/{0..3}.jpg   the four views, by `lastmeter views` (below)
    spot_collection.json               this collector's record: starts, poses, labels

The four views of a capture (the stitched front, left, back, right turned 180 degrees, as
the reference's `ImageFetcher.get_four_images` saves them) are made by `BIN views --cameras
DIR --out DIR` after each capture when `--lastmeter BIN` has that subcommand; otherwise only
the captures are recorded, and `lastmeter views --dataset DATASET` writes every view later.
No stitching runs in Python: the robot side needs no OpenGL and no imaging library.

Resumable: run the same command again and finished trajectories (their `actions.csv`) are
kept. Stop with Ctrl-C: the robot stands still, then sits and powers off.
"""

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import spot_client  # noqa: E402
from spot_client import (  # noqa: E402
    RobotStopped, SpotCamera, SpotError, SpotRobot, STEP_M, STEP_RAD, spot_call,
)

TOLERANCE = 0.1  # the reference's DISCRETIZED_TOLERANCE, metres / radians
MAX_STEPS = 100  # as `sim collect`: the expert needs about 20 from the paper's starts
RECORD_FILE = "spot_collection.json"
GOAL_WAYPOINT = "Goal_Pose"


# ---------------------------------------------------------------------------
# The expert and the starts (src/sim/expert.rs)
# ---------------------------------------------------------------------------

def pose_error(x, y, yaw):
    """The expert's error from the body's pose (x, y, yaw) in the goal frame."""
    s, c = math.sin(yaw), math.cos(yaw)
    return (c * x + s * y, -s * x + c * y, yaw)


def expert_classes(x, y, yaw):
    """The expert's label (classes 0/1/2 = -, 0, + per axis) at the pose (x, y, yaw) in the goal frame."""
    return tuple(0 if e > TOLERANCE else 2 if e < -TOLERANCE else 1 for e in pose_error(x, y, yaw))


def training_starts():
    """The paper's 715 training starts (radius m, approach angle deg, heading deg), in
    `lastmeter sim collect`'s order."""
    return [(r, a * 15.0, h * 30.0) for r in (0.3, 0.45, 0.6, 0.9, 1.2) for a in range(-6, 7) for h in range(-5, 6)]


def subset(starts, n):
    """n of `starts` spread evenly, with their indices (as `sim collect --subset n`)."""
    if n >= len(starts):
        return list(enumerate(starts))
    return [(k, starts[k]) for k in (i * len(starts) // n for i in range(n))]


def parse_starts(text):
    starts = []
    for item in filter(None, (s.strip() for s in text.split(";"))):
        try:
            r, a, h = (float(v) for v in item.split(":"))
        except ValueError:
            raise SpotError(f"--starts: {item!r} is not RADIUS:ANGLE_DEG:HEADING_DEG") from None
        if not all(math.isfinite(v) for v in (r, a, h)) or r < 0:
            raise SpotError(f"--starts: {item!r}: expected finite numbers and a radius >= 0")
        starts.append((r, a, h))
    if not starts:
        raise SpotError("--starts: no start given")
    return list(enumerate(starts))


def start_offset(start):
    """A start's pose (x, y, yaw rad) in the goal frame."""
    r, angle, heading = start
    a = math.radians(angle)
    return (-r * math.cos(a), r * math.sin(a), math.radians(heading))


# ---------------------------------------------------------------------------
# GraphNav: the goal waypoint, localisation, navigation
# ---------------------------------------------------------------------------

class GoalWaypoint:
    """The GraphNav map's goal waypoint (by annotation name), the body's pose relative to it,
    and navigation to a pose relative to it (as the reference's GraphCore / GraphNavigator)."""

    TERMINAL_FAILURES = ("STATUS_NO_ROUTE", "STATUS_NO_LOCALIZATION", "STATUS_LOST", "STATUS_STUCK",
                         "STATUS_COMMAND_TIMED_OUT", "STATUS_ROBOT_IMPAIRED", "STATUS_CONSTRAINT_FAULT",
                         "STATUS_COMMAND_OVERRIDDEN", "STATUS_NOT_LOCALIZED_TO_ROUTE", "STATUS_LEASE_ERROR",
                         "STATUS_AREA_CALLBACK_ERROR")

    def __init__(self, session, name=GOAL_WAYPOINT, graph_dir=None, rpc_timeout_s=10.0):
        from bosdyn.client.graph_nav import GraphNavClient
        from bosdyn.client.robot_state import RobotStateClient

        self._session = session
        self._nav = session.client(GraphNavClient)
        self._state = session.client(RobotStateClient)
        self._rpc = rpc_timeout_s
        self.name = name
        with spot_call("reading Spot's GraphNav map"):
            if graph_dir is not None:
                self._upload(graph_dir)
            self.graph = self._nav.download_graph(timeout=self._rpc)
        waypoints = list(self.graph.waypoints) if self.graph is not None else []
        matches = [wp for wp in waypoints if wp.annotations.name == name]
        if not matches:
            names = sorted({wp.annotations.name for wp in waypoints if wp.annotations.name})
            have = f"its waypoints are named {', '.join(names[:12])}" if names else "it has no named waypoint"
            raise SpotError(f"the GraphNav map on Spot has no waypoint named {name!r} ({have}); record one where "
                            "the robot stands at the goal (docs/SPOT.md, On a Spot)")
        if len(matches) > 1:
            raise SpotError(f"the GraphNav map has {len(matches)} waypoints named {name!r}; keep one")
        self.waypoint = matches[0]
        self._by_id = {wp.id: wp for wp in waypoints}
        self._localize_if_needed()

    def _upload(self, graph_dir):
        """Clears the robot's map and uploads `graph_dir` (graph, waypoint_snapshots/,
        edge_snapshots/: what the SDK's recording examples download), as the reference does."""
        from bosdyn.api.graph_nav import map_pb2

        def read(path, message):
            try:
                with open(path, "rb") as f:
                    message.ParseFromString(f.read())
            except OSError as e:
                raise SpotError(f"--graph: cannot read {path}: {e.strerror}") from None
            except Exception:
                raise SpotError(f"--graph: {path} is not a GraphNav {type(message).__name__}") from None
            return message

        graph = read(os.path.join(graph_dir, "graph"), map_pb2.Graph())
        self._nav.clear_graph(timeout=self._rpc)
        response = self._nav.upload_graph(graph=graph, generate_new_anchoring=not graph.anchoring.anchors,
                                          timeout=self._rpc)
        for snapshot_id in response.unknown_waypoint_snapshot_ids:
            snapshot = read(os.path.join(graph_dir, "waypoint_snapshots", snapshot_id), map_pb2.WaypointSnapshot())
            self._nav.upload_waypoint_snapshot(snapshot, timeout=self._rpc)
        for snapshot_id in response.unknown_edge_snapshot_ids:
            snapshot = read(os.path.join(graph_dir, "edge_snapshots", snapshot_id), map_pb2.EdgeSnapshot())
            self._nav.upload_edge_snapshot(snapshot, timeout=self._rpc)

    def _localize_if_needed(self):
        """Localises on the nearest fiducial when the robot is not localised (the reference's
        `_set_initial_localization_fiducial`)."""
        from bosdyn.api.graph_nav import nav_pb2
        from bosdyn.client.frame_helpers import get_odom_tform_body

        with spot_call("localising Spot on its GraphNav map"):
            if self._nav.get_localization_state(timeout=self._rpc).localization.waypoint_id:
                return
            odom_T_body = get_odom_tform_body(self._state.get_robot_state(timeout=self._rpc).kinematic_state.transforms_snapshot)
            try:
                self._nav.set_localization(initial_guess_localization=nav_pb2.Localization(),
                                           ko_tform_body=odom_T_body.to_proto(), timeout=self._rpc)
            except Exception as e:
                raise SpotError(f"Spot is not localised on its GraphNav map and no fiducial localised it "
                                f"({type(e).__name__}); localise it on the tablet first") from None

    def body_pose(self):
        """The body's pose (x, y, yaw rad) in the goal waypoint's frame."""
        from bosdyn.client.math_helpers import SE3Pose

        goal_id = self.waypoint.id
        with spot_call("asking GraphNav where Spot is"):
            # Asked relative to the goal waypoint; robot software that localises to another
            # waypoint anyway gets the reference's composition through both waypoints.
            loc = self._nav.get_localization_state(waypoint_id=goal_id, timeout=self._rpc).localization
        if not loc.waypoint_id:
            raise SpotError("Spot is not localised on its GraphNav map any more (GraphNav lost it)")
        if loc.waypoint_id == goal_id:
            pose = SE3Pose.from_proto(loc.waypoint_tform_body)
        else:
            other = self._by_id.get(loc.waypoint_id)
            if other is None:
                raise SpotError(f"GraphNav localised Spot to waypoint {loc.waypoint_id}, which is not in its map")
            goal_T_ko = SE3Pose.from_proto(self.waypoint.waypoint_tform_ko)
            other_T_ko = SE3Pose.from_proto(other.waypoint_tform_ko)
            pose = goal_T_ko.mult(other_T_ko.inverse()).mult(SE3Pose.from_proto(loc.waypoint_tform_body))
        return (pose.x, pose.y, pose.rotation.to_yaw())

    def navigate_to(self, offset, timeout_s=120.0):
        """Walks to `offset` (x, y, yaw rad in the goal frame) and returns when GraphNav reports
        the goal reached; re-issues the command every half second as the reference does, so
        that an e-stop or Ctrl-C ends it at once."""
        from bosdyn.api.geometry_pb2 import SE2Pose, Vec2
        from bosdyn.api.graph_nav import graph_nav_pb2
        from bosdyn.client.exceptions import ResponseError

        what = f"walking to ({offset[0]:+.2f} m, {offset[1]:+.2f} m, {math.degrees(offset[2]):+.0f} deg) from {self.name}"
        goal = SE2Pose(position=Vec2(x=offset[0], y=offset[1]), angle=offset[2])
        status_name = graph_nav_pb2.NavigationFeedbackResponse.Status.Name
        command_id = None
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            with spot_call(what):
                try:
                    command_id = self._nav.navigate_to(self.waypoint.id, 1.0, command_id=command_id,
                                                       destination_waypoint_tform_body_goal=goal, timeout=self._rpc)
                except ResponseError as e:
                    raise self._stopped(what, spot_client.sdk_error(e, what)) from None
            time.sleep(0.5)
            with spot_call(what):
                status = self._nav.navigation_feedback(command_id, timeout=self._rpc).status
            if status == graph_nav_pb2.NavigationFeedbackResponse.STATUS_REACHED_GOAL:
                return
            if status_name(status) in self.TERMINAL_FAILURES:
                raise self._stopped(what, SpotError(f"{what}: GraphNav gave up ({status_name(status)})"))
        raise SpotError(f"{what}: not reached within {timeout_s:.0f} s")

    def _stopped(self, what, fallback):
        try:
            why = spot_client._estop_description(self._state, self._rpc)
        except Exception:
            why = None
        return RobotStopped(f"{what}: {why}") if why else fallback


# ---------------------------------------------------------------------------
# The four views of a capture (a lastmeter subcommand; none in Python)
# ---------------------------------------------------------------------------

class ViewWriter:
    """`BIN views --cameras DIR --out DIR` when the binary has that subcommand."""

    def __init__(self, binary):
        self.binary = binary
        self.available = False
        if binary:
            try:
                probe = subprocess.run([binary, "views", "--help"], capture_output=True, text=True, timeout=60)
                self.available = probe.returncode == 0
            except (OSError, subprocess.TimeoutExpired) as e:
                raise SpotError(f"--lastmeter {binary}: cannot run it ({e})") from None

    def write(self, cameras_dir, out_dir):
        if not self.available:
            return False
        run = subprocess.run([self.binary, "views", "--cameras", cameras_dir, "--out", out_dir, "--force"],
                             capture_output=True, text=True)
        if run.returncode != 0:
            last = (run.stderr.strip().splitlines() or ["(no message)"])[-1]
            raise SpotError(f"lastmeter views {cameras_dir}: {last}")
        return True


# ---------------------------------------------------------------------------
# The collection
# ---------------------------------------------------------------------------

def _write_text(path, text):
    tmp = path + ".partial"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _pose_json(p):
    return {"x": p[0], "y": p[1], "yaw_deg": math.degrees(p[2])}


class Collector:
    """Drives the reference's procedure; `run()` returns the record it writes."""

    def __init__(self, goal, camera, robot, out, prompt, starts, views=None, max_steps=MAX_STEPS, log=print):
        self.goal, self.camera, self.robot = goal, camera, robot
        self.out, self.prompt, self.starts = out, prompt, starts
        self.views = views or ViewWriter(None)
        self.max_steps = max_steps
        self.log = log

    def _record_step(self, step_dir):
        cameras = os.path.join(step_dir, "cameras")
        if os.path.isdir(step_dir):
            shutil.rmtree(step_dir)
        self.camera.capture(cameras)
        self.views.write(cameras, step_dir)

    def _check_out(self):
        record_path = os.path.join(self.out, RECORD_FILE)
        if os.path.isdir(self.out) and os.listdir(self.out):
            try:
                with open(record_path) as f:
                    earlier = json.load(f)
            except (OSError, ValueError):
                raise SpotError(f"--out {self.out}: exists, is not empty and holds no {RECORD_FILE}; "
                                "collect into a new directory") from None
            earlier_starts = [t["start"] for t in earlier.get("trajectories", [])]
            same = (earlier.get("prompt") == self.prompt and earlier.get("waypoint") == self.goal.name
                    and earlier_starts in ([], [self._start_json(i, s) for i, s in self.starts]))
            if not same:
                raise SpotError(f"--out {self.out}: an earlier collection with another prompt, waypoint or starts; "
                                "collect into a new directory")
            return {t["name"]: t for t in earlier["trajectories"] if t.get("complete")}
        os.makedirs(self.out, exist_ok=True)
        return {}

    @staticmethod
    def _start_json(index, start):
        return {"start_index": index, "radius": start[0], "angle_deg": start[1], "heading_deg": start[2]}

    def _write_record(self, trajectories, started):
        record = {
            "prompt": self.prompt,
            "waypoint": self.goal.name,
            "tolerance": TOLERANCE,
            "step_m": STEP_M,
            "step_rad": STEP_RAD,
            "views_written": self.views.available,
            "trajectories_total": len(trajectories),
            "steps_total": sum(t["steps"] for t in trajectories if t.get("complete")),
            "seconds": round(time.time() - started, 3),
            "trajectories": trajectories,
        }
        _write_text(os.path.join(self.out, RECORD_FILE), json.dumps(record, indent=1) + "\n")
        return record

    def run(self, goal_only=False):
        started = time.time()
        done = self._check_out()
        _write_text(os.path.join(self.out, "target_object.txt"), self.prompt + "\n")
        goal_dir = os.path.join(self.out, "Goal_Images")
        if not os.path.isdir(os.path.join(goal_dir, "cameras")):
            self.log(f"goal: walking to {self.goal.name}")
            self.goal.navigate_to((0.0, 0.0, 0.0))
            self._record_step(goal_dir)
        trajectories = [dict(self._pending(k, index, start)) for k, (index, start) in enumerate(self.starts)]
        if goal_only:
            return self._write_record([], started)
        for k, (index, start) in enumerate(self.starts):
            name = trajectories[k]["name"]
            if name in done and os.path.isfile(os.path.join(self.out, name, "actions.csv")):
                trajectories[k] = done[name]
                continue
            trajectories[k] = self._trajectory(name, index, start)
            self._write_record(trajectories, started)
        return self._write_record(trajectories, started)

    def _pending(self, k, index, start):
        return {"name": f"{k:03d}", "start": self._start_json(index, start), "complete": False, "steps": 0}

    def _trajectory(self, name, index, start):
        traj_dir = os.path.join(self.out, name)
        if os.path.isdir(traj_dir):
            shutil.rmtree(traj_dir)  # an interrupted earlier try
        os.makedirs(traj_dir)
        self.log(f"trajectory {name}: start r={start[0]} m, angle={start[1]} deg, heading={start[2]} deg")
        self.goal.navigate_to(start_offset(start))
        poses, labels, errors = [], [], []
        for step in range(self.max_steps):
            self._record_step(os.path.join(traj_dir, f"{step:02d}"))
            pose = self.goal.body_pose()
            label = expert_classes(*pose)
            poses.append(pose)
            labels.append(label)
            errors.append(pose_error(*pose))
            self.log(f"  step {step:02d}: pose x={pose[0]:+.3f} y={pose[1]:+.3f} yaw={math.degrees(pose[2]):+.1f} deg"
                     f" -> {label[0]} {label[1]} {label[2]}")
            if label == (1, 1, 1):
                self.robot.stand_still()
                break
            self.robot.move_by(*((c - 1) * d for c, d in zip(label, (STEP_M, STEP_M, STEP_RAD))))
        complete = labels[-1] == (1, 1, 1)
        if complete:
            # Written last: a trajectory with its actions.csv is complete (what a resumed run keeps).
            _write_text(os.path.join(traj_dir, "actions.csv"), "".join(f"{a} {b} {c}\n" for a, b, c in labels))
        else:
            self.robot.stand_still()
            shutil.rmtree(traj_dir)
            self.log(f"trajectory {name}: no stop within {self.max_steps} steps; dropped", file=sys.stderr)
        final = poses[-1]
        return {
            "name": name,
            "start": self._start_json(index, start),
            "complete": complete,
            "steps": len(labels),
            "poses": [_pose_json(p) for p in poses],
            "labels": [list(l) for l in labels],
            "errors": [list(e) for e in errors],
            "final_translation_error_m": math.hypot(final[0], final[1]),
            "final_yaw_error_deg": abs(math.degrees(final[2])),
        }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description="Collects expert demonstrations on Spot in the reference's dataset layout "
                    "(what `lastmeter extract` reads).",
        epilog="The last line of stdout is one JSON summary. Exit 0: collected, 1: error.")
    ap.add_argument("--robot", required=True, metavar="HOST", help="the Spot's address")
    ap.add_argument("--out", required=True, metavar="DATASET", help="the dataset directory (new, or an earlier run to resume)")
    ap.add_argument("--prompt", required=True, help="the target object's name, e.g. chair (target_object.txt)")
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--subset", type=int, metavar="N", help="N of the 715 training starts, spread as `sim collect --subset N`")
    which.add_argument("--starts", metavar="R:A:H;...", help="starts: radius m, approach angle deg, heading deg")
    which.add_argument("--goal-only", action="store_true", help="only target_object.txt and Goal_Images")
    ap.add_argument("--waypoint", default=GOAL_WAYPOINT, help=f"the goal waypoint's name in the map (default {GOAL_WAYPOINT})")
    ap.add_argument("--graph", metavar="MAP_DIR", help="upload this GraphNav map first (graph, waypoint_snapshots/, "
                                                       "edge_snapshots/); default: the map already on Spot")
    ap.add_argument("--lastmeter", metavar="BIN", help="write the four views of each capture with `BIN views`")
    ap.add_argument("--max-steps", type=int, default=MAX_STEPS, help=f"per trajectory (default {MAX_STEPS})")
    ap.add_argument("--verbose", action="store_true", help="the Spot SDK's log too")
    spot_client.add_spot_arguments(ap)
    args = ap.parse_args(argv)

    def log(text, file=None):
        print(text, file=file or sys.stderr, flush=True)

    try:
        if args.subset is not None and args.subset < 1:
            raise SpotError("--subset: expected at least 1")
        if not args.prompt.strip():
            raise SpotError("--prompt: empty")
        starts = (parse_starts(args.starts) if args.starts else
                  subset(training_starts(), args.subset) if args.subset else list(enumerate(training_starts())))
        spot_client.require_sdk()
        spot_client.quiet_sdk_logging(args.verbose)
        views = ViewWriter(args.lastmeter)
        if not views.available:
            log("note: no `lastmeter views` (--lastmeter): recording the raw captures only; "
                "`lastmeter views --dataset DATASET` writes the four views later")
        session = spot_client.session_from_args(args, "lastmeter-collect")
        with session:
            goal = GoalWaypoint(session, args.waypoint, args.graph)
            camera = SpotCamera(session, args.out, keep=True)
            robot = SpotRobot(session)
            collector = Collector(goal, camera, robot, args.out, args.prompt.strip(), starts, views, args.max_steps, log)
            try:
                record = collector.run(goal_only=args.goal_only)
            except BaseException:
                try:
                    robot.stand_still()
                except Exception as e:  # the original error says more
                    log(f"warning: could not stop the robot: {e}")
                raise
    except (Exception, KeyboardInterrupt) as e:
        message = "interrupted" if isinstance(e, KeyboardInterrupt) else str(e)
        log(f"error: {message}")
        print(json.dumps({"outcome": "error", "reason": spot_client.error_reason(e), "error": message}), flush=True)
        return 1
    summary = {k: v for k, v in record.items() if k != "trajectories"}
    summary.update(outcome="collected", out=args.out,
                   complete=sum(1 for t in record["trajectories"] if t.get("complete")))
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
