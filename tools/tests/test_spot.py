"""The Spot side against tools/fake_spot.py: the real Spot SDK over loopback TLS.

    ~/.venvs/lastmeter-spot/bin/python -m unittest discover -s tools/tests

needs the venv of tools/requirements-spot.txt (tools/install-spot-venv.sh) and a lastmeter
binary: $LASTMETER_BIN, else target/{release,debug}/lastmeter.
The episodes run `lastmeter serve` with the small fixture weights (tests/fixtures/e2e/weights).
"""

import contextlib
import io
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import unittest

TOOLS = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REPO = os.path.dirname(TOOLS)
sys.path.insert(0, TOOLS)

WEIGHTS = os.path.join(REPO, "tests", "fixtures", "e2e", "weights")
USER, PASSWORD = "operator", "s3cret"


def find_binary():
    candidates = [os.environ.get("LASTMETER_BIN"),
                  os.path.join(REPO, "target", "release", "lastmeter"), os.path.join(REPO, "target", "debug", "lastmeter")]
    return next((c for c in candidates if c and os.path.isfile(c) and os.access(c, os.X_OK)), None)


BIN = find_binary()

try:
    import bosdyn.client  # noqa: F401
    import fake_spot
    import spot_client
    import spot_collect
    SDK = None
except ImportError as e:  # the suite is meant for the Spot venv; say so instead of failing obscurely
    SDK = f"the Spot SDK venv is needed (tools/install-spot-venv.sh): {e}"

# CI sets LASTMETER_REQUIRE_SPOT=1: there a missing SDK or binary fails instead of skipping.
if os.environ.get("LASTMETER_REQUIRE_SPOT") == "1" and (SDK or BIN is None):
    raise SystemExit(f"LASTMETER_REQUIRE_SPOT=1: {SDK or 'no lastmeter binary ($LASTMETER_BIN, target/*/lastmeter)'}")


def run_main(main, args):
    """Runs a tool's main() in this process; returns (exit code, stdout, stderr, last JSON line)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(args)
    lines = out.getvalue().strip().splitlines()
    last = json.loads(lines[-1]) if lines else None
    return code, out.getvalue(), err.getvalue(), last


def spot_args(fake):
    return ["--robot", "127.0.0.1", "--port", str(fake.port), "--cert", fake.cert_path,
            "--user", USER, "--password", PASSWORD]


def same_pose(a, b, tol=1e-9):
    return abs(a[0] - b[0]) < tol and abs(a[1] - b[1]) < tol and abs(fake_spot.wrap(a[2] - b[2])) < tol


@unittest.skipIf(SDK, SDK)
@unittest.skipIf(BIN is None, "no lastmeter binary ($LASTMETER_BIN, target/*/lastmeter)")
class SpotTest(unittest.TestCase):
    GOAL = (-1.0, 0.0, 0.0)  # the default scene's goal pose (src/sim/scene.rs)

    def setUp(self):
        self.tmp = tempfile.mkdtemp(prefix="lastmeter-spot-test-")
        self.addCleanup(shutil.rmtree, self.tmp, True)

    def fake(self, start, goal=GOAL, scene="builtin:default", **kw):
        fake = fake_spot.FakeSpot(USER, PASSWORD, start_pose=start, goal_pose=goal,
                                  images=fake_spot.SimImages(BIN, scene), **kw).start()
        self.addCleanup(fake.stop)
        return fake

    def goal_capture(self, fake):
        """The cameras at the fake's current pose, captured through the SDK (no power, no motion)."""
        session = spot_client.SpotSession("127.0.0.1", USER, PASSWORD, port=fake.port, cert=fake.cert_path, power=False)
        with session:
            camera = spot_client.SpotCamera(session, self.tmp, keep=True)
            return camera.capture(os.path.join(self.tmp, "goal"))

    def episode(self, fake, goal_dir, *extra):
        args = ["--lastmeter", BIN, "--weights", WEIGHTS, "--goal", goal_dir, "--prompt", "chair",
                "--own-estop", "--estop-timeout", "3", *spot_args(fake), *extra]
        return run_main(spot_client.main, args)

    def kinds(self, fake):
        return [kind for _, kind, _ in fake.commands]

    def when_commanded(self, fake, kind, action, count=1, timeout=60.0):
        """Calls `action()` from a thread once the fake has executed `count` commands of `kind`."""
        def watch():
            deadline = time.time() + timeout
            while time.time() < deadline:
                if self.kinds(fake).count(kind) >= count:
                    action()
                    return
                time.sleep(0.01)
        thread = threading.Thread(target=watch, daemon=True)
        thread.start()
        return thread

    # -- the client ---------------------------------------------------------

    def test_capture_directory_matches_the_camera_json_form(self):
        fake = self.fake(self.GOAL)
        capture = self.goal_capture(fake)
        files = sorted(os.listdir(capture))
        self.assertEqual(files, sorted([f"{n}.jpg" for n in spot_client.SPOT_CAMERAS]
                                       + [f"{n}.json" for n in spot_client.FRONT_CAMERAS]))
        with open(os.path.join(capture, "frontleft_fisheye_image.json")) as f:
            model = json.load(f)
        self.assertEqual(sorted(model), ["body_T_image_sensor", "height", "image", "intrinsics", "name",
                                         "vision_T_body", "width"])
        self.assertEqual((model["name"], model["image"], model["width"], model["height"]),
                         ("frontleft_fisheye_image", "frontleft_fisheye_image.jpg", 640, 480))
        self.assertAlmostEqual(model["intrinsics"]["fx"], 330.1)
        self.assertAlmostEqual(model["body_T_image_sensor"]["position"]["x"], 0.415)
        # vision_T_body: the fake's vision frame is odom offset by (0.4, -0.2, 7 deg).
        expected = fake_spot.compose(fake.vision_T_odom, self.GOAL)
        self.assertAlmostEqual(model["vision_T_body"]["position"]["x"], expected[0])
        self.assertAlmostEqual(model["vision_T_body"]["position"]["y"], expected[1])
        # The server takes it as an observation.
        with spot_client.LastmeterServer(BIN, WEIGHTS) as server:
            reply = server.request({"cmd": "set_goal", "cameras": capture, "prompt": "chair"})
            self.assertTrue(reply["ok"])

    def test_episode_at_the_goal_reaches_done(self):
        fake = self.fake(self.GOAL)
        goal = self.goal_capture(fake)
        code, out, err, last = self.episode(fake, goal)
        self.assertEqual(code, 0, out + err)
        self.assertEqual((last["outcome"], last["steps"]), ("succeeded", 2), out + err)
        kinds = self.kinds(fake)
        # Set up, two stops (zero velocity), then the session's own stop, sit and power off.
        self.assertEqual(kinds, ["power_on", "stand", "velocity", "velocity", "velocity", "safe_power_off"], kinds)
        self.assertFalse(fake.motors_on)
        self.assertIsNone(fake.lease, "the lease was returned")
        self.assertEqual(len(fake.captures), 1 + 2, "the goal, then one capture per step")

    def test_episode_moves_settle_before_the_next_step(self):
        start = (-1.4, 0.3, math.radians(20.0))
        fake = self.fake(self.GOAL)
        goal = self.goal_capture(fake)
        fake.set_pose(start)
        code, out, err, last = self.episode(fake, goal, "--time-limit", "4")
        self.assertEqual(last["outcome"], "timed_out", out + err)
        self.assertEqual(code, spot_client.EXIT_TIMED_OUT)
        moves = [(t, d) for t, kind, d in fake.commands if kind == "trajectory"]
        self.assertGreaterEqual(len(moves), 1, fake.commands)
        captures = fake.captures[1:]
        pose = start
        for (t, details), action in zip(moves, [a for a in last["actions"] if any(a.values())]):
            # The command is the action as a body-frame displacement of the pose it started from ...
            expected = fake_spot.compose(pose, (action["x"] * spot_client.STEP_M, action["y"] * spot_client.STEP_M,
                                                action["theta"] * spot_client.STEP_RAD))
            self.assertTrue(same_pose(details["goal_odom"], expected), (details, expected))
            # ... and the next step's capture sees the body settled there.
            after = [p for tc, p in captures if tc > t]
            if after:
                self.assertTrue(same_pose(after[0], details["goal_odom"]), (after[0], details))
            pose = details["goal_odom"]

    def test_estop_mid_episode_stops_the_robot(self):
        fake = self.fake(self.GOAL)
        goal = self.goal_capture(fake)
        fake.set_pose((-1.5, -0.3, math.radians(-25.0)))
        self.when_commanded(fake, "trajectory", fake.press_estop)
        code, out, err, last = self.episode(fake, goal, "--time-limit", "60")
        self.assertEqual(code, spot_client.EXIT_ERROR, out + err)
        self.assertEqual(last["outcome"], "error")
        self.assertEqual(last["reason"], "robot_stopped", last)
        self.assertIn("e-stopped", last["error"])
        self.assertNotIn("Traceback", err)
        kinds = self.kinds(fake)
        after = kinds[kinds.index("estop") + 1:]
        self.assertEqual([k for k in after if k in ("trajectory", "velocity", "navigate_to", "stand")], [],
                         "nothing moved the robot after the e-stop")
        stopped_at = fake.pose()
        time.sleep(0.3)
        self.assertEqual(fake.pose(), stopped_at)
        self.assertFalse(fake.motors_on)

    def test_lost_connection_stops_the_robot(self):
        fake = self.fake(self.GOAL)
        goal = self.goal_capture(fake)
        fake.set_pose((-1.6, 0.4, math.radians(30.0)))
        dropped = []
        self.when_commanded(fake, "trajectory", lambda: (dropped.append(time.time()), fake.drop_connection()))
        code, out, err, last = self.episode(fake, goal, "--time-limit", "60")
        self.assertEqual(code, spot_client.EXIT_ERROR, out + err)
        self.assertEqual(last["reason"], "connection_lost", last)
        self.assertIn("lost the connection", last["error"])
        self.assertNotIn("Traceback", err)
        self.assertGreater(fake.calls_refused_after_drop, 0)
        executed_after = [k for t, k, _ in fake.commands if t > dropped[0] and k != "estop"]
        self.assertEqual(executed_after, [], "no command reached the robot after the drop")
        # The program's e-stop endpoint stops checking in: the robot stops by itself.
        deadline = time.time() + 8
        while time.time() < deadline and fake.motors_on:
            with fake.lock:
                fake.update()
            time.sleep(0.1)
        self.assertTrue(fake.estopped())
        self.assertFalse(fake.motors_on)
        self.assertFalse(fake.body.moving())

    def test_user_mistakes_are_one_line(self):
        fake = self.fake(self.GOAL)
        goal = self.goal_capture(fake)
        base = ["--lastmeter", BIN, "--weights", WEIGHTS, "--goal", goal, "--prompt", "chair", "--robot", "127.0.0.1",
                "--port", str(fake.port), "--cert", fake.cert_path]
        env = {k: os.environ.pop(k) for k in ("BOSDYN_CLIENT_USERNAME", "BOSDYN_CLIENT_PASSWORD") if k in os.environ}
        self.addCleanup(os.environ.update, env)
        cases = [
            (base, "spot", "Spot credentials"),
            (base + ["--user", USER, "--password", "wrong"], "spot", "refused the login"),
            (["--lastmeter", BIN, "--weights", os.path.join(self.tmp, "none"), "--goal", goal, "--prompt", "chair",
              "--robot", "127.0.0.1", "--port", str(fake.port), "--cert", fake.cert_path, "--user", USER,
              "--password", PASSWORD], "server", "lastmeter serve"),
            (base + ["--user", USER, "--password", PASSWORD], "spot", "lease is held by tablet"),
            (base + ["--user", USER, "--password", PASSWORD], "spot", "e-stopped"),
        ]
        for i, (args, reason, text) in enumerate(cases):
            if i == 3:  # the tablet holds the lease
                from bosdyn.api import lease_pb2
                fake.lease = (lease_pb2.Lease(resource="body", epoch=fake.lease_epoch, sequence=[99]),
                              lease_pb2.LeaseOwner(client_name="tablet"))
            if i == 4:
                fake.lease = None
                fake.press_estop("the operator's e-stop")
            code, out, err, last = run_main(spot_client.main, args)
            self.assertEqual(code, 1, out + err)
            self.assertEqual(last["reason"], reason, last)
            self.assertIn(text, last["error"])
            self.assertNotIn("\n", last["error"])
            self.assertNotIn("Traceback", err)
            self.assertEqual(len([l for l in err.splitlines() if l.startswith("error:")]), 1, err)
        self.assertNotIn("power_on", self.kinds(fake), "no mistake got as far as powering the robot")

    # -- the collector --------------------------------------------------------

    def test_collector_labels_equal_the_simulator_expert(self):
        # A scene whose goal is turned (60 degrees) and off the origin, so that the frames matter.
        scene_dir = os.path.join(self.tmp, "scene")
        os.makedirs(scene_dir)
        scene = os.path.join(scene_dir, "scene.json")
        with open(scene, "w") as f:
            json.dump({"prompt": "chair", "room": {"min": [-3.5, -3.5], "max": [3.0, 3.0]},
                       "goal": {"x": -0.5, "y": -0.9, "yaw_deg": 60.0},
                       "target": {"mesh": "builtin:chair", "position": [0.0, -0.034], "yaw_deg": -120.0}}, f)
        # The simulator's expert: `sim collect` records every pose and label. Subset 4 (starts
        # 0, 178, 357, 536) has no pose whose error lies within 1e-9 of the 0.1 threshold, where
        # the last bits of two float computations could decide differently.
        sim = os.path.join(self.tmp, "sim")
        run = subprocess.run([BIN, "sim", "collect", "--scene", scene, "--subset", "4", "--out", sim],
                             capture_output=True, text=True)
        self.assertEqual(run.returncode, 0, run.stderr)
        with open(os.path.join(sim, "sim_collection.json")) as f:
            record = json.load(f)
        g = record["goal"]
        goal = (g["x"], g["y"], math.radians(g["yaw_deg"]))

        fake = self.fake(fake_spot.compose(goal, (-2.0, 0.5, 1.0)), goal=goal, scene=scene)
        out = os.path.join(self.tmp, "dataset")
        code, stdout, err, last = run_main(spot_collect.main, [*spot_args(fake), "--out", out, "--prompt", "chair",
                                                               "--subset", "4", "--own-estop", "--lastmeter", BIN])
        self.assertEqual(code, 0, stdout + err)
        self.assertEqual(last["complete"], 4, last)

        with open(os.path.join(out, "target_object.txt")) as f:
            self.assertEqual(f.read(), "chair\n")
        capture_files = sorted([f"{n}.jpg" for n in spot_client.SPOT_CAMERAS] + [f"{n}.json" for n in spot_client.FRONT_CAMERAS])
        self.assertEqual(sorted(os.listdir(os.path.join(out, "Goal_Images", "cameras"))), capture_files)
        with open(os.path.join(out, spot_collect.RECORD_FILE)) as f:
            ours = json.load(f)
        captures = [p for _, p in fake.captures]
        self.assertTrue(same_pose(captures[0], goal), "the goal images are taken at the goal waypoint")
        k = 1
        for sim_traj, our_traj in zip(record["trajectories"], ours["trajectories"]):
            name = sim_traj["name"]
            self.assertEqual(our_traj["start"]["start_index"], sim_traj["start_index"])
            with open(os.path.join(sim, name, "actions.csv")) as f:
                sim_labels = f.read()
            with open(os.path.join(out, name, "actions.csv")) as f:
                self.assertEqual(f.read(), sim_labels, f"trajectory {name}: labels")
            steps = sorted(d for d in os.listdir(os.path.join(out, name)) if d.isdigit())
            self.assertEqual(steps, [f"{s:02d}" for s in range(sim_traj["steps"])])
            for s in steps:
                self.assertEqual(sorted(os.listdir(os.path.join(out, name, s, "cameras"))), capture_files)
            for s, p in enumerate(sim_traj["poses"]):
                world = (p["x"], p["y"], math.radians(p["yaw_deg"]))
                self.assertTrue(same_pose(captures[k], world), f"{name}/{s:02d}: {captures[k]} vs {world}")
                measured = our_traj["poses"][s]
                self.assertTrue(same_pose((measured["x"], measured["y"], math.radians(measured["yaw_deg"])),
                                          fake_spot.relative(world, goal)), f"{name}/{s:02d}: GraphNav pose")
                k += 1
        self.assertEqual(k, len(captures))
        # The binary of this tree has `lastmeter views`: every capture got its four views, and
        # `lastmeter extract` reads the dataset as one the reference collected.
        self.assertTrue(last["views_written"], out)
        for d in [os.path.join(out, "Goal_Images")] + [os.path.join(out, "000", "00")]:
            self.assertEqual(sorted(f for f in os.listdir(d) if f.endswith(".jpg")), ["0.jpg", "1.jpg", "2.jpg", "3.jpg"])
        emb = os.path.join(self.tmp, "emb")
        run = subprocess.run([BIN, "extract", "--weights", WEIGHTS, "--out", emb, "--keep-undetected", out],
                             capture_output=True, text=True, timeout=600)
        self.assertEqual(run.returncode, 0, run.stderr)
        self.assertTrue(os.path.isfile(os.path.join(emb, "goal.safetensors")), os.listdir(emb))

    def test_collector_without_the_goal_waypoint_is_one_line(self):
        fake = self.fake(self.GOAL, with_goal_waypoint=False)
        code, out, err, last = run_main(spot_collect.main, [*spot_args(fake), "--out", os.path.join(self.tmp, "d"),
                                                            "--prompt", "chair", "--subset", "1", "--own-estop"])
        self.assertEqual(code, 1, out + err)
        self.assertIn("no waypoint named 'Goal_Pose'", last["error"])
        self.assertIn("waypoint_0", last["error"])
        self.assertNotIn("Traceback", err)
        self.assertNotIn("navigate_to", self.kinds(fake))


class ExpertTest(unittest.TestCase):
    """The Python expert against the Rust one's documented cases (src/sim/expert.rs tests)."""

    @unittest.skipIf(SDK, SDK)
    def test_cases_and_starts(self):
        self.assertEqual(len(spot_collect.training_starts()), 715)
        self.assertEqual([k for k, _ in spot_collect.subset(spot_collect.training_starts(), 4)], [0, 178, 357, 536])
        self.assertEqual(spot_collect.expert_classes(-1.0, 0.0, 0.0), (2, 1, 1), "behind the goal: forward")
        self.assertEqual(spot_collect.expert_classes(0.0, 1.0, 0.0), (1, 0, 1), "left of the goal: right")
        self.assertEqual(spot_collect.expert_classes(0.0, 0.0, 0.5), (1, 1, 0), "turned left: turn right")
        self.assertEqual(spot_collect.expert_classes(0.05, -0.05, 0.05), (1, 1, 1))


if __name__ == "__main__":
    unittest.main()
