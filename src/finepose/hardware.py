"""The hardware configuration (``hardware.toml``): which robot and cameras, at which addresses.

Without a hardware file everything runs in the digital twin. With one, :func:`open_hardware`
builds the devices it names and hands back a :class:`Hardware` (robot, camera set, rig
calibration, tracker); ``finepose demo``, ``plan`` and ``run`` take ``--hardware FILE`` and call
it (``plan``/``run``: ``with open_hardware(load_hardware_config(path), scene=scene) as hw:`` then
use ``hw.robot`` as the :class:`~finepose.robot.Robot` and ``hw.measure`` as the servo loop's
``measure(frames)``). The file (every key optional except where said; paths relative to the file)::

    [hardware]
    name = "STRESS-SPEC cell"
    scene = "stress-spec.toml"         # twin scene: sample, instrument, twin devices (default: shipped)
    seed = 0                           # twin world seed
    sample = "markers.csv"             # reference markers (finepose.sample.load_markers; default: the scene's scan)
    instrument = "stress-spec"         # finepose plan --hardware: a preset name or an instrument.json

    [robot]
    backend = "simple_message"         # "twin" (default) or "simple_message" (Stäubli VAL3 driver)
    address = "192.168.0.254"          # required for simple_message: IPv4, IPv6 or a host name
    motion_port = 11000
    state_port = 11002
    arm = "tx2-60l"                    # preset name or robot .toml file
    connect_timeout_s = 3.0
    reply_timeout_s = 2.0
    feedback_timeout_s = 1.0
    move_timeout_s = 60.0
    joint_margin_deg = 0.5             # commands stay this far inside the joint limits
    max_joint_step_deg = 120.0         # largest change of any joint in one move (catches IK branch flips)
    speed_fraction = 0.05              # of the maximum joint speed
    max_speed_fraction = 0.25

    [cameras]
    backend = "genicam"                # "twin" (default), "genicam" or "folder"
    producer = "/opt/pylon/lib/gentlproducer/gtl/ProducerGEV.cti"   # genicam; "viky" = the virtual one
    rig_calibration = "rig.json"       # genicam/folder: CameraRig file (twin: the scene's calibrated rig)
    exposure_ms = 20.0                 # default for every camera (omit for devices without ExposureTime)
    pixel_format = "Mono12"            # default for every camera
    max_skew_ms = 5.0                  # largest spread of one frame set's timestamps
    timeout_s = 2.0                    # per-frame fetch timeout

    [[cameras.camera]]                 # one table per camera (genicam, folder)
    name = "cam0"                      # rig camera name
    serial = "22183101"                # genicam: device serial number
    path = "recording/cam0"            # folder: the replay folder
    exposure_ms = 15.0                 # per-camera override (also pixel_format)

Unknown sections or keys, wrong types, bad addresses or ports raise
:class:`~finepose.errors.FileFormatError` naming the key. No secrets are needed.
"""

from __future__ import annotations

import ipaddress
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import FileFormatError, InputError

__all__ = ["Hardware", "HardwareConfig", "MirroredRobot", "PlanHardware", "attach_run_hardware", "describe_hardware",
           "load_hardware_config", "open_hardware", "plan_hardware", "validate_address"]

ROBOT_BACKENDS = ("twin", "simple_message")
CAMERA_BACKENDS = ("twin", "genicam", "folder")

_HARDWARE = {"name": "", "scene": "", "seed": 0, "sample": "", "instrument": ""}
_ROBOT = {"backend": "twin", "address": "", "motion_port": 11000, "state_port": 11002, "arm": "tx2-60l",
          "connect_timeout_s": 3.0, "reply_timeout_s": 2.0, "feedback_timeout_s": 1.0, "move_timeout_s": 60.0,
          "joint_margin_deg": 0.5, "max_joint_step_deg": 120.0, "speed_fraction": 0.05, "max_speed_fraction": 0.25}
_CAMERAS = {"backend": "twin", "producer": "", "rig_calibration": "", "exposure_ms": 0.0, "pixel_format": "",
            "max_skew_ms": 5.0, "timeout_s": 2.0, "camera": []}
_CAMERA = {"name": "", "serial": "", "path": "", "exposure_ms": 0.0, "pixel_format": ""}

_HOSTNAME = re.compile(r"^(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def validate_address(address: str, where: str = "address") -> str:
    """An IPv4/IPv6 literal or an RFC 1123 host name; raises :class:`FileFormatError` otherwise."""
    a = str(address).strip()
    if not a:
        raise FileFormatError(f"{where}: an address is required (IPv4, IPv6 or a host name)")
    try:
        return str(ipaddress.ip_address(a))
    except ValueError:
        pass
    if re.fullmatch(r"[0-9.]+", a):
        raise FileFormatError(f"{where}: {a!r} is not a valid IPv4 address")
    if not _HOSTNAME.match(a):
        raise FileFormatError(f"{where}: {a!r} is neither an IP address nor a valid host name")
    return a


def _table(given, defaults: dict, where: str) -> dict:
    if not isinstance(given, dict):
        raise FileFormatError(f"{where} must be a table")
    out = dict(defaults)
    for k, v in given.items():
        if k not in defaults:
            raise FileFormatError(f"{where}: unknown key {k!r}. Valid keys: " + ", ".join(sorted(defaults)))
        d = defaults[k]
        if isinstance(d, list):
            if not isinstance(v, list):
                raise FileFormatError(f"{where}.{k} must be an array of tables")
        elif isinstance(d, str):
            if not isinstance(v, str):
                raise FileFormatError(f"{where}.{k} must be a string, got {v!r}")
        elif isinstance(d, int) and not isinstance(d, bool) and not isinstance(d, float):
            if isinstance(v, bool) or not isinstance(v, int):
                raise FileFormatError(f"{where}.{k} must be an integer, got {v!r}")
        elif isinstance(d, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise FileFormatError(f"{where}.{k} must be a finite number, got {v!r}")
            v = float(v)
        out[k] = v
    return out


@dataclass(frozen=True)
class HardwareConfig:
    """A validated ``hardware.toml`` (defaults filled in, paths absolute)."""

    hardware: dict
    robot: dict
    cameras: dict
    source: str

    def path(self, value: str) -> Path | None:
        """A path of the file, relative to the file's folder (``None`` if empty)."""
        if not value:
            return None
        p = Path(value)
        return p if p.is_absolute() or not self.source else Path(self.source).parent / p


def load_hardware_config(path=None, *, data: dict | None = None) -> HardwareConfig:
    """Read and validate a hardware file (or an already parsed ``data`` dict)."""
    src = "" if path is None else str(path)
    where = f"hardware file {src}" if src else "hardware config"
    if data is None:
        p = Path(path)
        if not p.is_file():
            raise FileFormatError(f"{where}: does not exist")
        try:
            data = tomllib.loads(p.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise FileFormatError(f"{where}: not valid TOML: {exc}") from None
    for sec in data:
        if sec not in ("hardware", "robot", "cameras"):
            raise FileFormatError(f"{where}: unknown section [{sec}]. Valid sections: hardware, robot, cameras")
    hw = _table(data.get("hardware", {}), _HARDWARE, f"{where}: [hardware]")
    rb = _table(data.get("robot", {}), _ROBOT, f"{where}: [robot]")
    cm = _table(data.get("cameras", {}), _CAMERAS, f"{where}: [cameras]")

    def need(cond, key, what):
        if not cond:
            raise FileFormatError(f"{where}: {key} {what}")

    need(rb["backend"] in ROBOT_BACKENDS, "robot.backend", f"must be one of {', '.join(ROBOT_BACKENDS)}, "
                                                           f"got {rb['backend']!r}")
    if rb["backend"] == "simple_message":
        rb["address"] = validate_address(rb["address"], f"{where}: robot.address")
    for k in ("motion_port", "state_port"):
        need(0 < rb[k] < 65536, f"robot.{k}", f"must be a TCP port 1-65535, got {rb[k]}")
    need(rb["motion_port"] != rb["state_port"], "robot.state_port", "must differ from robot.motion_port")
    for k in ("connect_timeout_s", "reply_timeout_s", "feedback_timeout_s", "move_timeout_s", "max_joint_step_deg"):
        need(rb[k] > 0, f"robot.{k}", "must be > 0")
    need(rb["joint_margin_deg"] >= 0, "robot.joint_margin_deg", "must be >= 0")
    need(0 < rb["max_speed_fraction"] <= 1, "robot.max_speed_fraction", "must be in (0, 1]")
    need(0 < rb["speed_fraction"] <= rb["max_speed_fraction"], "robot.speed_fraction",
         f"must be in (0, max_speed_fraction = {rb['max_speed_fraction']}]")

    need(cm["backend"] in CAMERA_BACKENDS, "cameras.backend", f"must be one of {', '.join(CAMERA_BACKENDS)}, "
                                                             f"got {cm['backend']!r}")
    need(cm["max_skew_ms"] >= 0, "cameras.max_skew_ms", "must be >= 0")
    need(cm["timeout_s"] > 0, "cameras.timeout_s", "must be > 0")
    need(cm["exposure_ms"] >= 0, "cameras.exposure_ms", "must be > 0 (or omitted)")
    cams = []
    for i, c in enumerate(cm["camera"]):
        c = _table(c, _CAMERA, f"{where}: cameras.camera[{i}]")
        need(c["name"], f"cameras.camera[{i}].name", "is required (the rig camera name)")
        need(c["exposure_ms"] >= 0, f"cameras.camera[{i}].exposure_ms", "must be > 0 (or omitted)")
        if cm["backend"] == "genicam":
            need(c["serial"], f"cameras.camera[{i}].serial", "is required for genicam cameras")
        if cm["backend"] == "folder":
            need(c["path"], f"cameras.camera[{i}].path", "is required for folder cameras")
        cams.append(c)
    names = [c["name"] for c in cams]
    need(len(set(names)) == len(names), "cameras.camera", f"names repeat: {names}")
    serials = [c["serial"] for c in cams if c["serial"]]
    need(len(set(serials)) == len(serials), "cameras.camera", f"serials repeat: {serials}")
    if cm["backend"] in ("genicam", "folder"):
        need(cams, "cameras.camera", f"needs at least one [[cameras.camera]] table for backend {cm['backend']!r}")
        need(cm["rig_calibration"], "cameras.rig_calibration", f"is required for backend {cm['backend']!r}")
    if cm["backend"] == "genicam":
        need(cm["producer"], "cameras.producer", "is required for genicam cameras (a .cti file or 'viky')")
    cm["camera"] = cams
    return HardwareConfig(hw, rb, cm, src)


# ---------------------------------------------------------------------------------------- devices
class MirroredRobot:
    """A device robot with the twin's arm following it (``finepose demo --hardware``).

    Motion goes to ``device``; after each move the twin's :class:`~finepose.robot.SimulatedRobot`
    is moved to the joints the device reports, so the twin's truth (``true_pose``) and its
    cameras see the sample where the controller put it. Everything else is the device's.
    """

    def __init__(self, device, twin):
        self.device, self.twin = device, twin

    @property
    def arm(self):
        return self.device.arm

    def joints(self):
        return self.device.joints()

    def pose(self):
        return self.device.pose()

    def move_joints(self, q):
        out = self.device.move_joints(q)
        self.twin.move_joints(self.device.joints())
        return out

    def move_pose(self, T_base_flange, *, near=None):
        out = self.device.move_pose(T_base_flange, near=near)
        self.twin.move_joints(self.device.joints())
        return out

    def __getattr__(self, name):  # truth and twin-only members (true_pose, errors, time_s, ...)
        return getattr(self.twin, name)


@dataclass
class Hardware:
    """The opened devices of a hardware file. Close it (or use ``with``) to release them.

    Attributes
    ----------
    robot : Robot
        :class:`~finepose.robot.simple_message.SimpleMessageRobot` or the twin's SimulatedRobot.
    cameras : CameraSet or None
        ``None`` for the twin backend (the twin measures from simulated detections).
    rig : CameraRig
        The calibrated rig the tracker uses.
    tracker : Tracker
    config : HardwareConfig
    scene : Scene or None
    """

    robot: object
    cameras: object
    rig: object
    tracker: object
    config: HardwareConfig
    scene: object = None
    _session: object = None

    def measure(self, frames: int = 1):
        """The servo loop's ``measure(frames)``: a :class:`finepose.servo.PoseMeasurement` from the cameras.

        With twin cameras this is the scene's own measurement; otherwise ``frames`` frame sets
        are grabbed, detected and tracked and their poses averaged (chordal mean, mean translation).
        """
        from .errors import TrackingError
        from .geometry import chordal_mean, transform_from
        from .servo import PoseMeasurement
        from .tracking.live import measure_pose

        if self.cameras is None:
            return self.scene.measure(frames)
        poses, covs, counts, last = [], [], [], None
        for _ in range(max(1, int(frames))):
            try:
                m = measure_pose(self.cameras, self.tracker).pose
            except TrackingError as exc:
                last = exc
                continue
            poses.append(m.T_rig_sample), covs.append(m.covariance), counts.append(m.n_markers)
        if not poses:
            raise TrackingError(f"no frame gave a pose: {last}")
        T = np.stack(poses)
        R = chordal_mean(T[:, :3, :3]) if len(poses) > 1 else T[0, :3, :3]
        return PoseMeasurement(transform_from(R, T[:, :3, 3].mean(axis=0)), np.mean(covs, axis=0) / len(poses),
                               int(min(counts)), len(poses))

    def close(self) -> None:
        if self.cameras is not None:
            self.cameras.close()
        if self._session is not None:
            self._session.close()
        close = getattr(self.robot, "close", None) or getattr(getattr(self.robot, "device", None), "close", None)
        if close is not None:
            close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_robot(config: HardwareConfig, *, twin_robot=None):
    """The robot the file names: a connected :class:`SimpleMessageRobot`, or ``twin_robot``."""
    r = config.robot
    if r["backend"] == "twin":
        if twin_robot is None:
            raise InputError("robot.backend = 'twin' needs a scene (its SimulatedRobot)")
        return twin_robot
    from .robot import load_arm
    from .robot.simple_message import SimpleMessageRobot

    arm_spec = r["arm"]
    p = config.path(arm_spec) if arm_spec.endswith(".toml") else None
    return SimpleMessageRobot(
        r["address"], arm=load_arm(str(p) if p else arm_spec), motion_port=r["motion_port"],
        state_port=r["state_port"], connect_timeout_s=r["connect_timeout_s"], reply_timeout_s=r["reply_timeout_s"],
        feedback_timeout_s=r["feedback_timeout_s"], move_timeout_s=r["move_timeout_s"],
        joint_margin_rad=float(np.radians(r["joint_margin_deg"])),
        max_joint_step_rad=float(np.radians(r["max_joint_step_deg"])), speed_fraction=r["speed_fraction"],
        max_speed_fraction=r["max_speed_fraction"])


def open_cameras(config: HardwareConfig, *, scene=None):
    """``(CameraSet or None, rig, session)`` for the file's camera backend."""
    from .camera.devices import CameraSet, FolderCamera, TwinCamera
    from .camera.rig import CameraRig

    c = config.cameras
    skew, timeout = c["max_skew_ms"] * 1e-3, c["timeout_s"]
    if c["backend"] == "twin":
        if scene is None:
            raise InputError("cameras.backend = 'twin' needs a scene")
        if not c["camera"]:
            return None, scene.rig_est, None
        cams = [TwinCamera(scene, e["name"]) for e in c["camera"]]
        return CameraSet(cams, max_skew_s=skew, timeout_s=timeout), scene.rig_est, None
    rig = CameraRig.load(config.path(c["rig_calibration"]))
    unknown = [e["name"] for e in c["camera"] if e["name"] not in rig.names]
    if unknown:
        raise FileFormatError(f"hardware file {config.source}: cameras {unknown} are not in the rig calibration "
                              f"(rig cameras: {', '.join(rig.names)})")
    cams, session = [], None
    try:
        if c["backend"] == "folder":
            for e in c["camera"]:
                cams.append(FolderCamera(config.path(e["path"]), name=e["name"], serial=e["serial"],
                                         pixel_format=e["pixel_format"] or c["pixel_format"] or None))
        else:
            from .camera.devices_genicam import GenICamSession

            prod = c["producer"] if c["producer"] == "viky" else str(config.path(c["producer"]))
            session = GenICamSession(prod)
            for e in c["camera"]:
                exp = e["exposure_ms"] or c["exposure_ms"]
                cams.append(session.open(e["serial"], name=e["name"],
                                         pixel_format=e["pixel_format"] or c["pixel_format"] or None,
                                         exposure_s=exp * 1e-3 if exp else None))
        return CameraSet(cams, max_skew_s=skew, timeout_s=timeout), rig, session
    except BaseException:
        for cam in cams:
            cam.close()
        if session is not None:
            session.close()
        raise


def open_hardware(config: HardwareConfig, *, scene=None, mirror_twin: bool = False) -> Hardware:
    """Open every device of ``config``; the twin fills in what the file leaves to it.

    Parameters
    ----------
    config : HardwareConfig
    scene : finepose.sim.Scene, optional
        The twin (built from ``[hardware] scene``/``seed`` if omitted and needed).
    mirror_twin : bool
        With a device robot: return a :class:`MirroredRobot` so the twin follows it (the demo).
    """
    from .tracking import Tracker

    needs_scene = config.robot["backend"] == "twin" or config.cameras["backend"] == "twin" or mirror_twin \
        or not config.hardware["sample"]
    if scene is None and needs_scene:
        from .sim.scene import Scene

        scene = Scene(config.path(config.hardware["scene"]), seed=config.hardware["seed"])
    robot = cams = session = None
    try:
        robot = open_robot(config, twin_robot=None if scene is None else scene.robot)
        if mirror_twin and config.robot["backend"] != "twin":
            robot = MirroredRobot(robot, scene.robot)
        cams, rig, session = open_cameras(config, scene=scene)
    except BaseException:
        if robot is not None and hasattr(robot, "close"):
            robot.close()
        raise
    if config.hardware["sample"]:
        from .sample.io import load_markers

        ms = load_markers(config.path(config.hardware["sample"]))
        tol = scene.tolerance if scene is not None else 6e-5
        tracker = Tracker(rig, ms.P_sample, normals=ms.normals, tolerance=tol)
    elif rig is scene.rig_est:
        tracker = scene.tracker
    else:
        t = scene.tracker
        tracker = Tracker(rig, t.P_sample, normals=t.normals, tolerance=t.tolerance,
                          reference_sigma_m=t.reference_sigma_m)
    return Hardware(robot, cams, rig, tracker, config, scene, session)


# ---------------------------------------------------------------------------------------- plan and run
def _file_or_data(hardware) -> HardwareConfig:
    if isinstance(hardware, HardwareConfig):
        return hardware
    if isinstance(hardware, dict):  # as journaled by describe_hardware
        return load_hardware_config(hardware.get("file") or None, data=hardware["data"])
    return load_hardware_config(hardware)


def describe_hardware(path, *, probe: bool = True) -> dict:
    """A hardware file as a run journals it (``{"file", "data"}``), reopened on resume.

    Checked before the run's journal is created: the file, the cameras (the run's must be the
    twin's, :func:`attach_run_hardware`) and, with ``probe``, that the robot controller answers
    (one bounded connect, then the connection is closed; nothing is sent)."""
    cfg = load_hardware_config(path)
    _check_run_cameras(cfg)
    if probe and cfg.robot["backend"] != "twin":
        open_robot(cfg).close()
    data = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    return {"file": str(Path(cfg.source).resolve()), "data": data}


def _check_run_cameras(cfg: HardwareConfig) -> None:
    if cfg.cameras["backend"] != "twin":
        raise InputError(f"hardware file {cfg.source}: finepose run scores every point with the twin, so "
                         "cameras.backend must be 'twin' (check real cameras with 'finepose hw check')")
    if cfg.cameras["camera"]:
        raise InputError(f"hardware file {cfg.source}: finepose run measures with the twin's simulated "
                         "detections; drop the [[cameras.camera]] tables")


@dataclass(frozen=True)
class PlanHardware:
    """What ``finepose plan --hardware FILE`` takes from the file: the twin scene (the robot's base,
    the sample mount, the CAD cell), the instrument, and the arm and rig of the real set-up."""

    scene: str | None
    instrument: str
    setup: object  # finepose.planning.PlanSetup


def plan_hardware(path, *, scene=None, instrument=None) -> PlanHardware:
    """The planning inputs of a hardware file (``finepose plan --hardware``).

    ``[hardware] scene`` gives the scene (base frame, sample mount, start joints) and
    ``[hardware] instrument`` the instrument (a preset name or an instrument.json, relative to the
    file); ``scene``/``instrument`` (the command line's ``--scene``/``--instrument``) may not
    contradict them. The arm is ``[robot] arm`` when the robot is a device; the cameras whose
    sightlines are checked are the rig calibration file's for genicam/folder cameras, else the scene's.
    """
    from .planning import PlanSetup

    cfg = _file_or_data(path)
    hw_scene = cfg.path(cfg.hardware["scene"])
    if hw_scene is not None and not hw_scene.is_file():
        raise FileFormatError(f"hardware file {cfg.source}: [hardware] scene {hw_scene}: no such file")
    if scene is not None and hw_scene is not None and Path(scene).resolve() != hw_scene.resolve():
        raise InputError(f"--scene {scene} contradicts the hardware file's scene {hw_scene}; give one of them")
    scene_path = str(hw_scene) if hw_scene is not None else (None if scene is None else str(scene))
    inst = cfg.hardware["instrument"]
    if inst:
        from .instrument.model import instrument_preset_names

        inst = inst if inst in instrument_preset_names() else str(cfg.path(inst))
        if instrument not in (None, "stress-spec", inst):
            raise InputError(f"--instrument {instrument} contradicts the hardware file's instrument {inst}; "
                             "give one of them")
    else:
        inst = instrument or "stress-spec"
    setup = PlanSetup.from_scene(scene_path)
    changes = {}
    if cfg.robot["backend"] != "twin":
        from .robot import load_arm

        spec = cfg.robot["arm"]
        changes["arm"] = load_arm(str(cfg.path(spec)) if spec.endswith(".toml") else spec)
    if cfg.cameras["backend"] in ("genicam", "folder"):
        from .camera.rig import CameraRig

        rig = CameraRig.load(cfg.path(cfg.cameras["rig_calibration"]))
        names = [c["name"] for c in cfg.cameras["camera"]]
        missing = [n for n in names if n not in rig.names]
        if missing:
            raise FileFormatError(f"hardware file {cfg.source}: cameras {missing} are not in the rig calibration "
                                  f"(rig cameras: {', '.join(rig.names)})")
        changes["rig"] = CameraRig([rig[n] for n in names], name=rig.name)
    if changes:
        from dataclasses import replace

        setup = replace(setup, **changes)
    return PlanHardware(scene_path, inst, setup)


def attach_run_hardware(world, hardware) -> Hardware:
    """Put a hardware file's devices into a run's twin world (``finepose run --hardware``).

    The robot's moves go to the device and the twin's arm follows the joints it reports
    (:class:`MirroredRobot`), so the twin still measures (cameras ``twin``) and scores every point.
    When the device reports joints away from the twin's (a resumed run after a fault stopped the
    arm mid-move), the twin is first moved to them. Returns the opened :class:`Hardware`; the
    world's ``close()`` releases it.
    """
    cfg = _file_or_data(hardware)
    _check_run_cameras(cfg)
    twin = world.scene.robot
    hw = open_hardware(cfg, scene=world.scene, mirror_twin=True)
    if isinstance(hw.robot, MirroredRobot):
        try:
            q_dev = np.asarray(hw.robot.device.joints(), dtype=float)
            if float(np.max(np.abs(q_dev - twin.joints()))) > 1e-6:  # more than the wire's float32 rounding
                twin.move_joints(q_dev)
        except BaseException:
            hw.close()
            raise
    world.scene.robot = hw.robot
    world.hardware = hw
    return hw
