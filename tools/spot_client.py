#!/usr/bin/env python3
"""A client of `lastmeter serve`: the last-meter control loop of a Spot robot.

`lastmeter serve --weights WEIGHTS [--device cpu|wgpu]` loads the models once and
then speaks JSON lines on stdin/stdout: one request per line, one reply line per
request, in order. Nothing else is written to stdout (logs go to stderr).

Requests (`id` is optional, any JSON value, echoed in the reply):

    {"id": 1, "cmd": "set_goal", "views": VIEWS, "prompt": "chair"}
    {"id": 2, "cmd": "step", "views": VIEWS}
    {"id": 3, "cmd": "reset"}
    {"id": 4, "cmd": "shutdown"}

VIEWS is either a string, a directory holding the four views 0, 1, 2, 3
(.jpg, .jpeg or .png; front, right, back, left), or a list of 4 items, each a
path string or {"base64": "<base64 of the PNG/JPEG file bytes>"}.

Replies:

    set_goal -> {"id": 1, "ok": true, "prompt": "chair.", "goal_box": [x1, y1, x2, y2],
                 "goal_detected": true, "timings_ms": {...}}
    step     -> {"id": 2, "ok": true,
                 "action": {"x": -1|0|1, "y": -1|0|1, "theta": -1|0|1},
                 "classes": [cx, cy, ct], "logits": [[...], [...], [...]],
                 "box": [...], "goal_box": [...], "iou": 0.7 | null, "com_dx": 3.5 | null,
                 "aux_stop": false, "stop": false, "done": false,
                 "consecutive_stops": 0, "step": 1, "timings_ms": {...}}
    reset    -> {"id": 3, "ok": true}   new episode: stop counter and previous box
                                        cleared, goal kept
    shutdown -> {"id": 4, "ok": true}   then the server exits 0 (EOF on stdin too)
    any bad request (also `step` before `set_goal`)
             -> {"id": ..., "ok": false, "error": "message"}; the server keeps serving.

`done` is true when the stop action came on 2 consecutive steps (the server
counts). An action's signs are executed as body-frame displacements of 0.2 m
forward (x), 0.2 m to the left (y) and 0.2 rad counter-clockwise (theta); the
stop action (0, 0, 0) makes the robot stand still. An episode succeeds when
`done` comes and fails after 100 s.

Command line (replayed views, a logging robot; stdlib only):

    python3 tools/spot_client.py --lastmeter target/release/lastmeter --weights weights \\
        --goal DATASET/Goal_Images --prompt chair --replay DATASET/000/00 DATASET/000/01 ...

prints one line per step and, as the last line of stdout, one JSON object
{"outcome": "succeeded" | "timed_out" | "error", "steps": n, "elapsed_s": ..., ...}.
Exit status 0 on success, 2 on timeout, 1 on error.

On a robot (the Spot SDK: tools/requirements-spot.txt, tools/install-spot-venv.sh),
`--robot HOST` takes the place of `--replay`: `SpotSession` connects and sets the robot up
(login, time sync, e-stop, lease, power on, stand), `SpotCamera` sends Spot's five raw
cameras as a capture directory (`{"cmd": "step", "cameras": DIR}`; the server stitches the
front view), `SpotRobot` executes each action and waits until the body has settled:

    ~/.venvs/lastmeter-spot/bin/python tools/spot_client.py --lastmeter BIN --weights weights \\
        --goal DATASET/Goal_Images --prompt chair --robot HOST [--user U --password P]

Credentials come from --user/--password or BOSDYN_CLIENT_USERNAME/BOSDYN_CLIENT_PASSWORD.
`--goal` is a directory of four views or a capture directory (the five cameras). An e-stop,
a lost lease or a lost connection stops the robot and ends the episode with
{"outcome": "error", "reason": "robot_stopped" | "connection_lost" | ..., "error": "..."}.
docs/SPOT.md ("On a Spot") has the whole procedure.
"""

import argparse
import base64
import collections
import contextlib
import json
import logging
import os
import queue
import shutil
import subprocess
import sys
import threading
import time

STEP_M = 0.2  # displacement per action unit on x (forward) and y (left), metres
STEP_RAD = 0.2  # yaw per action unit, radians (~11.5 degrees)
TIME_LIMIT_S = 100.0
VIEW_EXTENSIONS = (".jpg", ".jpeg", ".png")

EXIT_SUCCEEDED, EXIT_ERROR, EXIT_TIMED_OUT = 0, 1, 2


class ServerError(RuntimeError):
    """The server answered a request with `ok: false`."""

    def __init__(self, request, reply):
        self.request = request
        self.reply = reply
        super().__init__(f"lastmeter serve refused {request.get('cmd')!r}: {reply.get('error', reply)}")


class ServerDied(RuntimeError):
    """The server process exited, or closed its stdout, before replying."""


class ProtocolError(RuntimeError):
    """The server's reply is not what the protocol says."""


# ---------------------------------------------------------------------------
# Views
# ---------------------------------------------------------------------------

def view_paths(directory):
    """The four view files 0, 1, 2, 3 (front, right, back, left) of a directory."""
    paths = []
    for index in range(4):
        found = [os.path.join(directory, f"{index}{ext}") for ext in VIEW_EXTENSIONS]
        found = [p for p in found if os.path.isfile(p)]
        if not found:
            raise FileNotFoundError(f"{directory}: no view {index} ({', '.join(f'{index}{e}' for e in VIEW_EXTENSIONS)})")
        paths.append(found[0])
    return paths


def encode_views(views, send_base64=False):
    """VIEWS for a request: a directory, or a list of 4 paths and/or bytes.

    Paths are sent as absolute paths, or with `send_base64` as the files' bytes;
    bytes (already-encoded PNG/JPEG images, e.g. from a camera) always go as base64.
    """
    if isinstance(views, (str, os.PathLike)):
        if not send_base64:
            return os.path.abspath(views)
        views = view_paths(views)
    views = list(views)
    if len(views) != 4:
        raise ValueError(f"expected 4 views (front, right, back, left), got {len(views)}")
    encoded = []
    for view in views:
        if isinstance(view, (bytes, bytearray)):
            encoded.append({"base64": base64.b64encode(view).decode("ascii")})
        elif send_base64:
            with open(view, "rb") as f:
                encoded.append({"base64": base64.b64encode(f.read()).decode("ascii")})
        else:
            encoded.append(os.path.abspath(view))
    return encoded


# ---------------------------------------------------------------------------
# The server process
# ---------------------------------------------------------------------------

class LastmeterServer:
    """`lastmeter serve` as a subprocess; `request(dict) -> dict`.

        with LastmeterServer("target/release/lastmeter", "weights") as server:
            server.request({"cmd": "set_goal", "views": "goal_dir", "prompt": "chair"})

    The server's stderr is drained in the background (when it dies, its last line
    goes into the message and its tail into `ServerDied.stderr_tail`), and echoed to
    ours with `echo_stderr`.
    """

    def __init__(self, binary, weights, device="cpu", extra_args=(), echo_stderr=False, stderr_lines=50):
        self.args = [binary, "serve", "--weights", weights, "--device", device, *extra_args]
        self._echo_stderr = echo_stderr
        self._stderr_tail = collections.deque(maxlen=stderr_lines)
        self._replies = queue.Queue()
        self._next_id = 1
        self._closed = False
        try:
            self.process = subprocess.Popen(
                self.args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                text=True, encoding="utf-8", bufsize=1,
            )
        except OSError as e:
            raise ServerDied(f"cannot start {' '.join(self.args)}: {e}") from e
        self._threads = [
            threading.Thread(target=self._read_stdout, daemon=True),
            threading.Thread(target=self._read_stderr, daemon=True),
        ]
        for thread in self._threads:
            thread.start()

    def _read_stdout(self):
        for line in self.process.stdout:
            self._replies.put(line)
        self._replies.put(None)  # EOF

    def _read_stderr(self):
        for line in self.process.stderr:
            self._stderr_tail.append(line.rstrip("\n"))
            if self._echo_stderr:
                sys.stderr.write(f"[lastmeter] {line}")
                sys.stderr.flush()

    def stderr_tail(self):
        return "\n".join(self._stderr_tail)

    def _died(self, what):
        try:
            code = self.process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            code = None
        for thread in self._threads[1:]:
            thread.join(timeout=1)  # let the last stderr lines arrive
        status = "is still running" if code is None else f"exited with status {code}"
        # One line: the server's last stderr line says why (its `lastmeter: error: ...`); the
        # whole tail stays on the exception.
        tail = self.stderr_tail()
        last = tail.splitlines()[-1].strip() if tail else ""
        died = ServerDied(f"lastmeter serve {what} ({status})" + (f": {last}" if last else ""))
        died.stderr_tail = tail
        return died

    def request(self, message, check=True, timeout=None):
        """Sends one request and returns its reply.

        An `id` is added when the message has none, and the reply must echo it.
        `ok: false` raises `ServerError` unless `check` is false; a dead server
        raises `ServerDied` (with its stderr), an unreadable reply `ProtocolError`.
        `timeout` (seconds, default none) bounds the wait for the reply.
        """
        if self._closed:
            raise ServerDied("lastmeter serve was closed")
        if "id" not in message:
            message = {"id": self._next_id, **message}
            self._next_id += 1
        if self.process.poll() is not None:
            raise self._died(f"died before {message.get('cmd')!r}")
        try:
            self.process.stdin.write(json.dumps(message) + "\n")
            self.process.stdin.flush()
        except (BrokenPipeError, OSError):
            raise self._died(f"died before reading {message.get('cmd')!r}") from None
        try:
            line = self._replies.get(timeout=timeout)
        except queue.Empty:
            raise ProtocolError(f"no reply to {message.get('cmd')!r} within {timeout} s") from None
        if line is None:
            self._replies.put(None)  # stay at EOF for later calls
            raise self._died(f"died while answering {message.get('cmd')!r}")
        try:
            reply = json.loads(line)
        except json.JSONDecodeError:
            raise ProtocolError(f"reply to {message.get('cmd')!r} is not JSON: {line.strip()[:200]!r}") from None
        if not isinstance(reply, dict) or "ok" not in reply:
            raise ProtocolError(f"reply to {message.get('cmd')!r} has no 'ok': {line.strip()[:200]!r}")
        if reply.get("id") != message["id"]:
            raise ProtocolError(f"reply id {reply.get('id')!r} does not match request id {message['id']!r}")
        if check and reply["ok"] is not True:
            raise ServerError(message, reply)
        return reply

    def close(self, timeout=10.0):
        """Sends `shutdown`, waits for the exit (kills after `timeout`); idempotent."""
        if self._closed:
            return self.process.returncode
        try:
            if self.process.poll() is None:
                self.request({"cmd": "shutdown"}, check=False, timeout=timeout)
        except (ServerDied, ProtocolError):
            pass
        finally:
            self._closed = True
            try:
                self.process.stdin.close()
            except OSError:
                pass
            try:
                self.process.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            for thread in self._threads:
                thread.join(timeout=1)
            for pipe in (self.process.stdout, self.process.stderr):
                try:
                    pipe.close()
                except OSError:
                    pass
        return self.process.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------
# Cameras and robots
# ---------------------------------------------------------------------------

CAPTURE_MARKER = "frontleft_fisheye_image.json"  # a capture directory of Spot's five cameras has it


def is_capture_dir(path):
    """Whether `path` is a capture directory (docs/SPOT.md) rather than four views."""
    return isinstance(path, (str, os.PathLike)) and os.path.isfile(os.path.join(path, CAPTURE_MARKER))


def observation_fields(views, send_base64=False):
    """The request fields of an observation: {"cameras": DIR} for a capture directory, else
    {"views": VIEWS}."""
    if is_capture_dir(views):
        return {"cameras": os.path.abspath(views)}
    return {"views": encode_views(views, send_base64)}


class Camera:
    """Gives the current observation."""

    def views(self):
        """4 views (front, right, back, left): file paths or PNG/JPEG bytes."""
        raise NotImplementedError

    def request_fields(self, send_base64=False):
        """The observation's fields in a `step` request."""
        return observation_fields(self.views(), send_base64)


class ReplayCamera(Camera):
    """The view sets of a list of directories, one per call, repeating the last."""

    def __init__(self, directories):
        if not directories:
            raise ValueError("ReplayCamera needs at least one directory")
        self._views = [view_paths(d) for d in directories]
        self._next = 0

    def views(self):
        views = self._views[min(self._next, len(self._views) - 1)]
        self._next += 1
        return views


class Robot:
    """Executes actions."""

    def move_by(self, dx_m, dy_m, dyaw_rad):
        """Moves the body by a body-frame displacement (x forward, y left, yaw
        counter-clockwise) and returns when it is done."""
        raise NotImplementedError

    def stand_still(self):
        """Stops and stands (the stop action)."""
        raise NotImplementedError


class LoggingRobot(Robot):
    """Records the commands in `commands` and prints them; moves nothing."""

    def __init__(self, stream=None):
        self.commands = []
        self._stream = stream

    def _log(self, text):
        print(f"  robot: {text}", file=self._stream or sys.stdout, flush=True)

    def move_by(self, dx_m, dy_m, dyaw_rad):
        self.commands.append(("move_by", dx_m, dy_m, dyaw_rad))
        self._log(f"move_by(dx={dx_m:+.2f} m, dy={dy_m:+.2f} m, dyaw={dyaw_rad:+.2f} rad)")

    def stand_still(self):
        self.commands.append(("stand_still",))
        self._log("stand_still()")


# ---------------------------------------------------------------------------
# Spot (the Spot SDK, `bosdyn-client`: tools/requirements-spot.txt). The SDK is imported
# only here and only when used, so the replay path above stays standard-library only.
# ---------------------------------------------------------------------------

class SpotError(RuntimeError):
    """A problem with Spot or its setup, in one line (a user mistake never shows a traceback)."""

    reason = "spot"


class RobotStopped(SpotError):
    """Spot stopped for a reason outside this program: an e-stop, the lease taken, power cut."""

    reason = "robot_stopped"


class ConnectionLost(SpotError):
    """Spot does not answer."""

    reason = "connection_lost"


SPOT_CAMERAS = ("frontleft_fisheye_image", "frontright_fisheye_image",
                "left_fisheye_image", "back_fisheye_image", "right_fisheye_image")
FRONT_CAMERAS = SPOT_CAMERAS[:2]


def require_sdk():
    try:
        import bosdyn.client  # noqa: F401
    except ImportError:
        raise SpotError("the Spot SDK (bosdyn-client) is not installed here: make its venv with "
                        "tools/install-spot-venv.sh and run this with that venv's python") from None


def spot_credentials(user=None, password=None, environ=None):
    """(user, password) from the arguments, else BOSDYN_CLIENT_USERNAME / BOSDYN_CLIENT_PASSWORD."""
    environ = os.environ if environ is None else environ
    user = user or environ.get("BOSDYN_CLIENT_USERNAME")
    password = password or environ.get("BOSDYN_CLIENT_PASSWORD")
    if not user or not password:
        missing = " and ".join(n for n, v in (("a user", user), ("a password", password)) if not v)
        raise SpotError(f"Spot credentials: {missing} missing; pass --user and --password, or set "
                        "BOSDYN_CLIENT_USERNAME and BOSDYN_CLIENT_PASSWORD")
    return user, password


def sdk_error(e, what):
    """A SpotError (one line) for an SDK exception raised while doing `what`."""
    from bosdyn.client import exceptions as x
    from bosdyn.client.lease import LeaseResponseError, NoSuchLease, LeaseNotOwnedByWallet

    name = type(e).__name__
    if isinstance(e, (x.UnauthenticatedError, x.PermissionDeniedError)):
        return SpotError(f"{what}: Spot refused this user ({name}); log in again")
    if isinstance(e, (x.InvalidClientCertificateError, x.NonexistentAuthorityError)):
        return ConnectionLost(f"{what}: the TLS connection to Spot failed ({name}); check --cert and the robot's address")
    if isinstance(e, x.RpcError):
        return ConnectionLost(f"{what}: lost the connection to Spot ({name})")
    if isinstance(e, (x.LeaseUseError, LeaseResponseError, NoSuchLease, LeaseNotOwnedByWallet)):
        return RobotStopped(f"{what}: this program no longer holds Spot's lease ({name}); another client took it")
    if isinstance(e, x.ResponseError):
        message = getattr(e, "error_message", "") or ""
        return SpotError(f"{what}: Spot refused ({name}{': ' + message if message else ''})")
    return SpotError(f"{what}: {name}: {e}")


@contextlib.contextmanager
def spot_call(what):
    """Turns the SDK's exceptions into one-line SpotErrors naming `what` was being done."""
    from bosdyn.client.exceptions import Error as SdkError
    from bosdyn.client.lease import Error as LeaseError

    try:
        yield
    except SpotError:
        raise
    except (SdkError, LeaseError) as e:
        raise sdk_error(e, what) from None


class _OneLine(logging.Handler):
    """The SDK's warnings as one line each on stderr, without tracebacks, each at most once
    (its keep-alive threads repeat the same error every period once the robot is gone)."""

    def __init__(self, stream=None):
        super().__init__(logging.WARNING)
        self._seen = set()
        self._stream = stream

    def emit(self, record):
        text = record.getMessage().strip().splitlines()
        line = f"spot sdk: {record.name}: {text[0] if text else record.levelname}"
        if line not in self._seen:
            self._seen.add(line)
            print(line, file=self._stream or sys.stderr, flush=True)


def quiet_sdk_logging(verbose=False, name="bosdyn"):
    """The SDK's log (logger `name`) through `_OneLine`."""
    logger = logging.getLogger(name)
    if not any(isinstance(h, _OneLine) for h in logger.handlers):
        logger.addHandler(_OneLine())
    logger.setLevel(logging.INFO if verbose else logging.WARNING)
    logger.propagate = False


def _estop_description(state_client, timeout):
    """Why Spot cannot move, from its state: the e-stops that stop it, or motor power off; None if neither."""
    from bosdyn.api import robot_state_pb2

    state = state_client.get_robot_state(timeout=timeout)
    stops = [f"{e.name}{' (' + e.state_description + ')' if e.state_description else ''}"
             for e in state.estop_states if e.state == robot_state_pb2.EStopState.STATE_ESTOPPED]
    if stops:
        return "Spot is e-stopped by " + ", ".join(stops)
    if state.power_state.motor_power_state != robot_state_pb2.PowerState.STATE_ON:
        return "Spot's motor power is off"
    return None


class SpotSession:
    """What a program sets up before it moves Spot, undone in reverse by `close()`.

    `open()`: connect (TLS to `host`, the SDK's robot certificate unless `cert`; `port` only for
    a non-standard one such as the fake Spot's), log in, time sync, the software e-stop, the
    body lease, motor power on and stand.

    - E-stop: by default an operator's e-stop must be configured and released (the tablet or an
      e-stop program). `own_estop=True` makes this program the e-stop instead: it replaces the
      robot's e-stop configuration with one endpoint of its own (possible only while motor power
      is off) and checks in from a thread; if this program dies or loses the robot, the robot
      stops after `estop_timeout_s`.
    - Lease: acquired, and kept alive from a thread; `take_lease=True` takes it from whoever
      holds it (the tablet), as the reference's scripts do.
    - Power: on and stand at open; at close the robot stands still, then sits and powers off
      when this connection powered it on or owns the e-stop (whose endpoint stops checking in),
      unless `stay_powered`.
    """

    def __init__(self, host, username, password, port=None, cert=None, client_name="lastmeter",
                 own_estop=False, estop_timeout_s=9.0, take_lease=False, stay_powered=False,
                 rpc_timeout_s=10.0, power=True):
        self.host, self._username, self._password = host, username, password
        self._port, self._cert, self._client_name = port, cert, client_name
        self._own_estop, self._estop_timeout_s = own_estop, estop_timeout_s
        self._take_lease, self._stay_powered, self._power = take_lease, stay_powered, power
        self.rpc_timeout_s = rpc_timeout_s
        self.robot = None
        self._estop_keepalive = None
        self._estop_endpoint = None
        self._lease_keepalive = None
        self._powered_here = False
        self._time_sync_started = False

    def __enter__(self):
        return self.open()

    def __exit__(self, *exc):
        self.close()

    def client(self, client_class):
        return self.robot.ensure_client(client_class.default_service_name)

    def open(self):
        require_sdk()
        import bosdyn.client
        from bosdyn.client.auth import InvalidLoginError
        from bosdyn.client.exceptions import RpcError
        from bosdyn.client.robot_state import RobotStateClient
        from bosdyn.client.time_sync import TimedOutError as TimeSyncTimedOut

        where = self.host + (f":{self._port}" if self._port else "")
        if self._own_estop and self._stay_powered:
            raise SpotError("--stay-powered with --own-estop: this program's e-stop endpoint stops checking in at "
                            "the end, which would cut the motors of a standing robot")
        try:
            sdk = bosdyn.client.create_standard_sdk(self._client_name, cert_resource_glob=self._cert)
        except IOError as e:
            raise SpotError(f"the robot certificate {self._cert}: {e}") from None
        self.robot = sdk.create_robot(self.host)
        if self._port:
            self.robot.update_secure_channel_port(int(self._port))
        try:
            self.robot.authenticate(self._username, self._password, timeout=self.rpc_timeout_s)
        except InvalidLoginError:
            raise SpotError(f"Spot at {where} refused the login of user {self._username!r}") from None
        except RpcError as e:
            raise ConnectionLost(f"cannot reach Spot at {where} ({type(e).__name__})") from None
        try:
            self._time_sync_started = True
            try:
                self.robot.time_sync.wait_for_sync(timeout_sec=self.rpc_timeout_s)
            except TimeSyncTimedOut:
                raise ConnectionLost(f"no time sync with Spot at {where} within {self.rpc_timeout_s} s") from None
            state = self.client(RobotStateClient)
            if self._own_estop:
                self._register_estop()
            elif self._power:
                why = _estop_description(state, self.rpc_timeout_s)
                if why and why.startswith("Spot is e-stopped"):
                    raise SpotError(f"{why}: release the operator's e-stop, or pass --own-estop to make "
                                    "this program the robot's e-stop")
            self._take_or_acquire_lease()
            if self._power:
                self._power_on_and_stand()
        except BaseException:
            self.close()
            raise
        return self

    def _register_estop(self):
        from bosdyn.client.estop import EstopClient, EstopEndpoint, EstopKeepAlive, MotorsOnError

        with spot_call("registering this program's e-stop endpoint"):
            client = self.client(EstopClient)
            endpoint = EstopEndpoint(client, name=self._client_name, estop_timeout=self._estop_timeout_s)
            quiet_sdk_logging(logging.getLogger("bosdyn").level <= logging.INFO, name=self._client_name)  # its logger
            try:
                endpoint.force_simple_setup()
            except MotorsOnError:
                raise SpotError("--own-estop: Spot's motors are on, and its e-stop configuration can only be "
                                "replaced with motor power off; power it off first") from None
            self._estop_endpoint = endpoint
            self._estop_keepalive = EstopKeepAlive(endpoint, rpc_timeout_seconds=min(self.rpc_timeout_s, self._estop_timeout_s))

    def _take_or_acquire_lease(self):
        from bosdyn.client.lease import LeaseClient, LeaseKeepAlive, ResourceAlreadyClaimedError

        with spot_call("taking Spot's lease"):
            client = self.client(LeaseClient)
            if self._take_lease:
                client.take(timeout=self.rpc_timeout_s)
            else:
                try:
                    client.acquire(timeout=self.rpc_timeout_s)
                except ResourceAlreadyClaimedError as e:
                    owner = e.response.lease_owner
                    who = owner.client_name or owner.user_name or "another client"
                    raise SpotError(f"Spot's lease is held by {who}: release it there (e.g. the tablet), "
                                    "or pass --take-lease") from None
            self._lease_keepalive = LeaseKeepAlive(client, must_acquire=False, return_at_exit=True)

    def _power_on_and_stand(self):
        from bosdyn.client.power import EstoppedError
        from bosdyn.client.robot_command import RobotCommandClient, blocking_stand

        with spot_call("powering Spot on"):
            if not self.robot.is_powered_on(timeout=self.rpc_timeout_s):
                try:
                    self.robot.power_on(timeout_sec=30, update_frequency=10.0, timeout=self.rpc_timeout_s)
                except EstoppedError:
                    raise RobotStopped("Spot refused to power on: it is e-stopped") from None
                self._powered_here = True
        with spot_call("standing Spot up"):
            blocking_stand(self.client(RobotCommandClient), timeout_sec=20, update_frequency=10.0)

    def close(self):
        """Stand still, power off when this connection powered it on or owns the e-stop, return
        the lease, release the e-stop. Best effort: with the robot gone each step fails fast and is reported once."""
        if self.robot is None:
            return
        from bosdyn.client.robot_command import RobotCommandClient, RobotCommandBuilder
        from bosdyn.client.robot_state import RobotStateClient

        def attempt(what, fn):
            try:
                with spot_call(what):
                    fn()
            except SpotError as e:
                print(f"warning: {e}", file=sys.stderr)

        robot, self.robot = self.robot, None
        try:
            commands = robot.ensure_client(RobotCommandClient.default_service_name)
            state = robot.ensure_client(RobotStateClient.default_service_name)
            moving_allowed = (self._power and self._time_sync_started and self._lease_keepalive is not None
                              and robot.time_sync.has_established_time_sync)
            powered = False
            if moving_allowed:
                try:
                    powered = robot.is_powered_on(timeout=self.rpc_timeout_s)
                except Exception:  # the robot is gone: nothing to stop from here
                    print("warning: Spot does not answer; its last command ends by itself"
                          + (", and this program's e-stop endpoint times out" if self._own_estop
                             else "; stop it with the e-stop"), file=sys.stderr)
            if powered:
                zero = RobotCommandBuilder.synchro_velocity_command(v_x=0.0, v_y=0.0, v_rot=0.0)
                attempt("stopping Spot", lambda: commands.robot_command(zero, end_time_secs=time.time() + 1.0,
                                                                         timeout=self.rpc_timeout_s))
                if (self._powered_here or self._own_estop) and not self._stay_powered:
                    from bosdyn.client.power import safe_power_off

                    attempt("sitting Spot down and powering it off",
                            lambda: safe_power_off(commands, state, timeout_sec=20, update_frequency=10.0,
                                                   timeout=self.rpc_timeout_s))
        finally:
            if self._lease_keepalive is not None:
                self._lease_keepalive.shutdown()  # returns the lease (a warning if the robot is gone)
                self._lease_keepalive = None
            if self._estop_keepalive is not None:
                self._estop_keepalive.shutdown()
                self._estop_keepalive = None
                attempt("releasing this program's e-stop endpoint",
                        lambda: self._estop_endpoint.deregister(timeout=self.rpc_timeout_s))
            if self._time_sync_started:
                robot.time_sync.stop()
            robot.shutdown()


class SpotRobot(Robot):
    """Executes actions on Spot (as the reference's `MotionController` and `_stop`).

    `robot` is a `bosdyn.client.Robot` (or a `SpotSession`) that is authenticated, time-synced,
    holds the lease, is powered on and standing: `SpotSession` does that setup.

    `move_by` sends a trajectory to the displaced pose, expressed in the odom (or vision)
    frame, and blocks until the body has settled there; `stand_still` commands zero velocity
    and waits `still_s`. When Spot refuses or drops a command, the reason is looked up (an
    e-stop, motor power off) and raised as `RobotStopped`; a lost connection raises
    `ConnectionLost`.
    """

    def __init__(self, robot, frame="odom", move_timeout_s=10.0, still_s=1.0, poll_s=0.05, rpc_timeout_s=10.0):
        require_sdk()
        from bosdyn.client.frame_helpers import ODOM_FRAME_NAME, VISION_FRAME_NAME
        from bosdyn.client.robot_command import RobotCommandClient
        from bosdyn.client.robot_state import RobotStateClient

        robot = getattr(robot, "robot", robot)  # a SpotSession or a Robot
        self._frame = {"odom": ODOM_FRAME_NAME, "vision": VISION_FRAME_NAME}[frame]
        self._commands = robot.ensure_client(RobotCommandClient.default_service_name)
        self._state = robot.ensure_client(RobotStateClient.default_service_name)
        self._move_timeout_s = move_timeout_s
        self._still_s = still_s
        self._poll_s = poll_s
        self._rpc = rpc_timeout_s

    def _stopped(self, what, fallback):
        """RobotStopped naming the e-stop / power state if that is why; else `fallback`."""
        try:
            why = _estop_description(self._state, self._rpc)
        except Exception:  # the robot is gone too: the original error says more
            why = None
        return RobotStopped(f"{what}: {why}") if why else fallback

    def _command(self, what, command, end_time_secs):
        from bosdyn.client.exceptions import ResponseError

        with spot_call(what):
            try:
                return self._commands.robot_command(command, end_time_secs=end_time_secs, timeout=self._rpc)
            except ResponseError as e:
                raise self._stopped(what, sdk_error(e, what)) from None

    def move_by(self, dx_m, dy_m, dyaw_rad):
        from bosdyn.api.basic_command_pb2 import RobotCommandFeedbackStatus
        from bosdyn.client import math_helpers
        from bosdyn.client.frame_helpers import BODY_FRAME_NAME, get_se2_a_tform_b
        from bosdyn.client.robot_command import RobotCommandBuilder

        what = f"move_by({dx_m:+.2f} m, {dy_m:+.2f} m, {dyaw_rad:+.2f} rad)"
        with spot_call(what):
            transforms = self._state.get_robot_state(timeout=self._rpc).kinematic_state.transforms_snapshot
        frame_tform_body = get_se2_a_tform_b(transforms, self._frame, BODY_FRAME_NAME)
        if frame_tform_body is None:
            raise SpotError(f"{what}: Spot's state has no {self._frame} -> body transform")
        frame_tform_goal = frame_tform_body * math_helpers.SE2Pose(x=dx_m, y=dy_m, angle=dyaw_rad)
        command = RobotCommandBuilder.synchro_se2_trajectory_point_command(
            goal_x=frame_tform_goal.x, goal_y=frame_tform_goal.y, goal_heading=frame_tform_goal.angle,
            frame_name=self._frame,
        )
        deadline = time.time() + self._move_timeout_s
        command_id = self._command(what, command, deadline)
        while time.time() < deadline:
            with spot_call(what):
                feedback = self._commands.robot_command_feedback(command_id, timeout=self._rpc)
            mobility = feedback.feedback.synchronized_feedback.mobility_command_feedback
            if mobility.status != RobotCommandFeedbackStatus.STATUS_PROCESSING:
                status = RobotCommandFeedbackStatus.Status.Name(mobility.status)
                raise self._stopped(what, SpotError(f"{what}: Spot stopped executing it ({status})"))
            trajectory = mobility.se2_trajectory_feedback
            if (trajectory.status == trajectory.STATUS_AT_GOAL
                    and trajectory.body_movement_status == trajectory.BODY_STATUS_SETTLED):
                return
            time.sleep(self._poll_s)
        raise self._stopped(what, SpotError(f"{what}: not reached within {self._move_timeout_s} s"))

    def stand_still(self):
        from bosdyn.client.robot_command import RobotCommandBuilder

        command = RobotCommandBuilder.synchro_velocity_command(v_x=0.0, v_y=0.0, v_rot=0.0)
        self._command("stand_still()", command, time.time() + 2 * self._still_s)
        time.sleep(self._still_s)


def _pose_json(pose):
    """A bosdyn.client.math_helpers.SE3Pose in the JSON form of docs/SPOT.md."""
    return {"position": {"x": pose.x, "y": pose.y, "z": pose.z},
            "rotation": {"w": pose.rot.w, "x": pose.rot.x, "y": pose.rot.y, "z": pose.rot.z}}


def write_capture(responses, directory):
    """Writes image responses of Spot's five cameras as a capture directory (docs/SPOT.md,
    "The five cameras in serve and step"): `<source>.jpg` for each, and for the front pair
    `<source>.json`, the camera's model (intrinsics, body -> sensor, vision -> body from the
    response's own transforms snapshot). JPEG bytes are written as Spot sends them; only RAW
    images need Pillow. Returns `directory`."""
    from bosdyn.api import image_pb2
    from bosdyn.client.frame_helpers import BODY_FRAME_NAME, get_a_tform_b, get_vision_tform_body

    by_name = {r.source.name: r for r in responses}
    missing = [n for n in SPOT_CAMERAS if n not in by_name]
    if missing:
        raise SpotError(f"Spot's image service sent no image of {', '.join(missing)}")
    os.makedirs(directory, exist_ok=True)
    for name in SPOT_CAMERAS:
        response = by_name[name]
        if response.status != image_pb2.ImageResponse.STATUS_OK:
            status = image_pb2.ImageResponse.Status.Name(response.status)
            raise SpotError(f"camera {name}: Spot could not capture it ({status})")
        shot, image = response.shot, response.shot.image
        if image.format == image_pb2.Image.FORMAT_JPEG:
            file_name, data = f"{name}.jpg", image.data
        elif image.format == image_pb2.Image.FORMAT_RAW:
            file_name, data = f"{name}.png", _raw_to_png(name, image)
        else:
            raise SpotError(f"camera {name}: image format {image_pb2.Image.Format.Name(image.format)} "
                            "(expected JPEG or RAW)")
        with open(os.path.join(directory, file_name), "wb") as f:
            f.write(data)
        if name not in FRONT_CAMERAS:
            continue
        source = response.source
        if not source.HasField("pinhole"):
            model = source.WhichOneof("camera_models") or "none"
            raise SpotError(f"camera {name}: Spot reports no pinhole model (its model: {model}); "
                            "the front stitch needs pinhole intrinsics")
        body_T_sensor = get_a_tform_b(shot.transforms_snapshot, BODY_FRAME_NAME, shot.frame_name_image_sensor)
        vision_T_body = get_vision_tform_body(shot.transforms_snapshot)
        if body_T_sensor is None or vision_T_body is None:
            raise SpotError(f"camera {name}: its transforms snapshot lacks body -> "
                            f"{shot.frame_name_image_sensor!r} or vision -> body")
        intrinsics = source.pinhole.intrinsics
        model = {
            "name": name,
            "image": file_name,
            "width": image.cols or source.cols,
            "height": image.rows or source.rows,
            "intrinsics": {"fx": intrinsics.focal_length.x, "fy": intrinsics.focal_length.y,
                           "cx": intrinsics.principal_point.x, "cy": intrinsics.principal_point.y},
            "body_T_image_sensor": _pose_json(body_T_sensor),
            "vision_T_body": _pose_json(vision_T_body),
        }
        with open(os.path.join(directory, f"{name}.json"), "w") as f:
            json.dump(model, f, indent=1)
    return directory


def _raw_to_png(name, image):
    import io

    from bosdyn.api import image_pb2
    try:
        from PIL import Image
    except ImportError:
        raise SpotError(f"camera {name}: Spot sent a RAW image; encoding it needs Pillow") from None
    modes = {image_pb2.Image.PIXEL_FORMAT_RGB_U8: "RGB", image_pb2.Image.PIXEL_FORMAT_GREYSCALE_U8: "L"}
    if image.pixel_format not in modes:
        raise SpotError(f"camera {name}: RAW pixel format {image_pb2.Image.PixelFormat.Name(image.pixel_format)} "
                        "(expected RGB_U8 or GREYSCALE_U8)")
    out = io.BytesIO()
    Image.frombytes(modes[image.pixel_format], (image.cols, image.rows), image.data).save(out, format="PNG")
    return out.getvalue()


class SpotCamera(Camera):
    """Spot's five fisheye cameras, each observation a capture directory for `serve`
    (`{"cameras": DIR}`); the server stitches the front pair as the reference does, and orders
    the views as the reference's `ImageFetcher.get_four_images` (docs/SPOT.md).

    Captures go to `directory/capture_NNNN/`; without `keep` each one is deleted once the next
    is taken (the server has read it by then). Images are requested as JPEG in RGB, at
    `quality_percent` (the reference asks for 100).
    """

    def __init__(self, robot, directory, keep=False, quality_percent=100, rpc_timeout_s=20.0):
        require_sdk()
        from bosdyn.api import image_pb2
        from bosdyn.client.image import ImageClient, build_image_request

        robot = getattr(robot, "robot", robot)
        self._images = robot.ensure_client(ImageClient.default_service_name)
        self._requests = [build_image_request(s, quality_percent=quality_percent, image_format=image_pb2.Image.FORMAT_JPEG,
                                              pixel_format=image_pb2.Image.PIXEL_FORMAT_RGB_U8) for s in SPOT_CAMERAS]
        self._directory, self._keep, self._rpc = directory, keep, rpc_timeout_s
        self._count = 0
        self._last = None

    def capture(self, directory):
        """One capture of the five cameras into `directory`; returns it."""
        with spot_call("capturing Spot's cameras"):
            responses = self._images.get_image(self._requests, timeout=self._rpc)
        return write_capture(responses, directory)

    def views(self):
        self._count += 1
        path = self.capture(os.path.join(self._directory, f"capture_{self._count:04d}"))
        if self._last is not None and not self._keep:
            shutil.rmtree(self._last, ignore_errors=True)
        self._last = path
        return path

    def request_fields(self, send_base64=False):
        return {"cameras": os.path.abspath(self.views())}

# ---------------------------------------------------------------------------
# The episode
# ---------------------------------------------------------------------------

def _action_signs(reply):
    try:
        action = reply["action"]
        signs = (action["x"], action["y"], action["theta"])
    except (KeyError, TypeError):
        raise ProtocolError(f"step reply has no action {{x, y, theta}}: {reply}") from None
    if any(s not in (-1, 0, 1) or isinstance(s, bool) for s in signs):
        raise ProtocolError(f"step reply's action is not signs -1/0/1: {action}")
    return signs


def run_episode(server, camera, robot, goal_views, prompt, time_limit_s=TIME_LIMIT_S, send_base64=False,
                clock=time.monotonic, on_step=None, request_timeout=None):
    """One episode: set the goal, then step until `done` or the time limit.

    `goal_views` is a directory of views, a capture directory of Spot's five cameras, or
    4 views (None: keep the server's goal; then `prompt` is unused). Each step sends the
    camera's observation (`camera.request_fields()`) and executes the action
    on `robot`: `stand_still()` on stop, else `move_by(signs * 0.2)`. The clock
    starts after the goal is set. `on_step(n, reply)` is called with each step's
    reply, before its motion. Any exception stops the robot before it propagates.

    Returns {"outcome": "succeeded" | "timed_out" | "lost", "steps": n, "elapsed_s": s,
    "actions": [{"x", "y", "theta"}, ...], "prompt": ..., "goal_box": ...,
    "goal_detected": ...}.
    """
    result = {"outcome": None, "steps": 0, "elapsed_s": 0.0, "actions": []}
    if goal_views is not None:
        goal = server.request({"cmd": "set_goal", **observation_fields(goal_views, send_base64), "prompt": prompt},
                              timeout=request_timeout)
        result.update(prompt=goal.get("prompt"), goal_box=goal.get("goal_box"), goal_detected=goal.get("goal_detected"))
        if goal.get("goal_detected") is False:
            print(f"warning: no {goal.get('prompt')!r} detected in the goal views", file=sys.stderr)
    server.request({"cmd": "reset"}, timeout=request_timeout)

    start = clock()
    try:
        while True:
            if clock() - start >= time_limit_s:
                robot.stand_still()
                result["outcome"] = "timed_out"
                break
            reply = server.request({"cmd": "step", **camera.request_fields(send_base64)},
                                   timeout=request_timeout)
            signs = _action_signs(reply)
            result["steps"] += 1
            result["actions"].append({"x": signs[0], "y": signs[1], "theta": signs[2]})
            if on_step is not None:
                on_step(result["steps"], reply)
            if reply.get("stop"):
                robot.stand_still()
            else:
                robot.move_by(signs[0] * STEP_M, signs[1] * STEP_M, signs[2] * STEP_RAD)
            if reply.get("lost"):
                # `serve --on-lost stop`: the target is not in view; the robot stands still and
                # the episode ends as a failure for the operator to handle.
                result["outcome"] = "lost"
                break
            if reply.get("done"):
                result["outcome"] = "succeeded"
                break
    except BaseException:
        try:
            robot.stand_still()
        except Exception as e:  # the original error matters more
            print(f"warning: could not stop the robot: {e}", file=sys.stderr)
        raise
    finally:
        result["elapsed_s"] = round(clock() - start, 3)
    return result


def format_step(n, reply):
    a = reply["action"]

    def num(v, fmt):
        return "null" if v is None else format(v, fmt)

    def sign(v):
        return f"{v:+d}" if v else "0"

    return (f"step {n}: action x={sign(a['x'])} y={sign(a['y'])} theta={sign(a['theta'])}"
            f"  iou={num(reply.get('iou'), '.3f')}  com_dx={num(reply.get('com_dx'), '.1f')}"
            f"  stop={str(bool(reply.get('stop'))).lower()}"
            + ("  (aux stop)" if reply.get("aux_stop") else "")
            + ("  done" if reply.get("done") else ""))


def add_spot_arguments(ap):
    """The command-line flags of a Spot connection (shared with tools/spot_collect.py)."""
    g = ap.add_argument_group("Spot (the Spot SDK)")
    g.add_argument("--user", help="Spot user (default: $BOSDYN_CLIENT_USERNAME)")
    g.add_argument("--password", help="Spot password (default: $BOSDYN_CLIENT_PASSWORD)")
    g.add_argument("--port", type=int, default=None, help="the robot's TLS port (default: the SDK's, 443)")
    g.add_argument("--cert", metavar="PEM", default=None,
                   help="the robot's CA certificate (default: the one the SDK ships)")
    g.add_argument("--own-estop", action="store_true",
                   help="make this program Spot's e-stop (replaces the robot's e-stop configuration; motor "
                        "power must be off); otherwise an operator's e-stop must be released")
    g.add_argument("--estop-timeout", type=float, default=9.0, metavar="S",
                   help="with --own-estop: Spot stops S seconds after this program stops checking in (default 9)")
    g.add_argument("--take-lease", action="store_true", help="take the lease from whoever holds it (the tablet)")
    g.add_argument("--stay-powered", action="store_true",
                   help="leave Spot standing at the end (default: sit and power off when this program powered it on)")
    return g


def session_from_args(args, client_name):
    user, password = spot_credentials(args.user, args.password)
    return SpotSession(args.robot, user, password, port=args.port, cert=args.cert, client_name=client_name,
                       own_estop=args.own_estop, estop_timeout_s=args.estop_timeout,
                       take_lease=args.take_lease, stay_powered=args.stay_powered)


def error_reason(e):
    if isinstance(e, SpotError):
        return e.reason
    if isinstance(e, (ServerDied, ServerError, ProtocolError)):
        return "server"
    if isinstance(e, KeyboardInterrupt):
        return "interrupted"
    return "error"


def main(argv=None):
    ap = argparse.ArgumentParser(
        description="Runs one last-meter episode against `lastmeter serve`: with replayed views and a logging "
                    "robot (--replay), or on a Spot (--robot).",
        epilog="The last line of stdout is one JSON object with the outcome. Exit 0: succeeded, 2: timed out, 1: error.",
    )
    ap.add_argument("--lastmeter", required=True, metavar="BIN", help="the lastmeter binary")
    ap.add_argument("--weights", required=True, metavar="W", help="the weights directory (docs/DESIGN.md layout)")
    ap.add_argument("--device", default="cpu", help="cpu or wgpu (default cpu)")
    ap.add_argument("--goal", required=True, metavar="DIR",
                    help="goal views 0,1,2,3, or a capture directory of Spot's five cameras")
    ap.add_argument("--prompt", required=True, help="the object's name, e.g. chair")
    source = ap.add_mutually_exclusive_group(required=True)
    source.add_argument("--replay", nargs="+", metavar="DIR",
                        help="current views, one directory per step (the last repeats)")
    source.add_argument("--robot", metavar="HOST", help="run on the Spot at HOST (its address)")
    ap.add_argument("--base64", action="store_true", help="send the images' bytes instead of their paths")
    ap.add_argument("--time-limit", type=float, default=TIME_LIMIT_S, metavar="S", help="seconds (default 100)")
    ap.add_argument("--request-timeout", type=float, default=None, metavar="S",
                    help="give up on a reply after S seconds (default: wait)")
    ap.add_argument("--captures", metavar="DIR", default=None,
                    help="with --robot: keep every capture directory here (default: a temporary directory, "
                         "each capture deleted after its step)")
    ap.add_argument("--verbose", action="store_true", help="echo the server's stderr (and the Spot SDK's log)")
    add_spot_arguments(ap)
    args = ap.parse_args(argv)

    def step_line(n, reply):
        print(format_step(n, reply), flush=True)

    def episode(server, camera, robot):
        return run_episode(server, camera, robot, args.goal, args.prompt, time_limit_s=args.time_limit,
                           send_base64=args.base64, on_step=step_line, request_timeout=args.request_timeout)

    try:
        if args.replay:
            camera = ReplayCamera(args.replay)
            robot = LoggingRobot()
            with LastmeterServer(args.lastmeter, args.weights, args.device, echo_stderr=args.verbose) as server:
                result = episode(server, camera, robot)
        else:
            require_sdk()
            quiet_sdk_logging(args.verbose)
            session = session_from_args(args, "lastmeter-client")
            if not is_capture_dir(args.goal):
                view_paths(args.goal)  # a missing goal is one line, before anything moves
            # The server first: a weights problem must not cost a robot setup.
            with LastmeterServer(args.lastmeter, args.weights, args.device, echo_stderr=args.verbose) as server:
                server.request({"cmd": "reset"}, timeout=args.request_timeout or 600)
                with contextlib.ExitStack() as stack:
                    captures = args.captures or stack.enter_context(_temporary_directory("lastmeter-captures-"))
                    stack.enter_context(session)
                    camera = SpotCamera(session, captures, keep=args.captures is not None)
                    robot = SpotRobot(session)
                    result = episode(server, camera, robot)
    except (Exception, KeyboardInterrupt) as e:  # one clear message and a JSON last line, whatever failed
        message = "interrupted" if isinstance(e, KeyboardInterrupt) else str(e)
        print(f"error: {message}", file=sys.stderr)
        print(json.dumps({"outcome": "error", "reason": error_reason(e), "error": message}), flush=True)
        return EXIT_ERROR
    print(json.dumps(result), flush=True)
    return EXIT_SUCCEEDED if result["outcome"] == "succeeded" else EXIT_TIMED_OUT


@contextlib.contextmanager
def _temporary_directory(prefix):
    import tempfile

    path = tempfile.mkdtemp(prefix=prefix)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
