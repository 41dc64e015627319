"""Seed 001 Experiments 1 and 2 on the twin: RRBC compensation and the rigid-body metrics.

The robot is the KUKA LWR 4+ with joint 3 locked (OPW preset ``lwr4-j3-locked``). Its controller
knows only the nominal model; the true flange pose comes from ``finepose.robot.ErrorModel``
(joint offsets, link errors, compliance, backlash, repeatability) with its systematic errors
scaled up to seed 001's several millimetres (seed 001 does not say which errors [16] injected). A marker plate on the flange carries three markers that a sensor
model (:mod:`finepose.sim.sensors`) measures in its own frame.

Experiment 1 (section 5.1): ``K`` target joint vectors scattered over the work volume; around each,
fiducials that deviate the last four joints by ``+-2, +-3, +-3, +-4`` degrees (16 sign patterns;
for 48 fiducials the 16 patterns at 0.5, 1 and 1.5 times those amplitudes, since [16]'s exact
layout is not in seed 001). ``X`` and ``Y`` are solved from all fiducials (Shah, as the paper),
the target corrections interpolated from the target's own fiducials (Eqs. 4-15).

Experiment 2 (section 5.2): ``J`` Cartesian poses; each reached with every valid IK branch of the
nominal model; poses with ``M >= 4`` branches give ``sigma_phi``.

Errors are measured as the paper measures them: the sensor-derived pose in the robot frame
against the robot's own (commanded, nominal) pose of the same joints.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..compensation import RRBC, RRBCResult
from ..errors import InputError
from ..geometry import apply, invert, transform_from, transform_from_rotvec
from ..metrics import delta_metric, distance_metric, identify_markers, phi_metric, pose_from_markers, psi_metric
from ..sim.sensors import MARKER_LAYOUTS, SENSOR_NAMES, PointSensor, sensor_model
from ..utils import as_rng, choose

__all__ = [
    "ExperimentConfig",
    "RRBCExperiment",
    "SimulatedRobot",
    "TABLE1",
    "default_config",
    "nominal_arm",
    "run_rrbc_experiment",
    "simulate_pose_table",
    "simulated_robot",
]

# Seed 001 Table 1 and section 6 (for side-by-side reports).
TABLE1 = {
    "A-exp (motion capture)": dict(median_pos_unc_mm=10.233, median_pos_cor_mm=0.301, gamma_pos=0.97,
                                   median_ang_unc_deg=0.626, median_ang_cor_deg=0.267, gamma_ang=0.57,
                                   sigma_L_over_L=(0.0025, 0.0028, 0.0024), psi_median_deg=0.035,
                                   sigma_delta_deg=0.405, sigma_phi_median_deg=0.285),
    "A-sim (simulation)": dict(median_pos_unc_mm=9.128, median_pos_cor_mm=0.228, gamma_pos=0.97,
                               median_ang_unc_deg=0.952, median_ang_cor_deg=0.010, gamma_ang=0.99),
    "B-exp (laser tracker)": dict(median_pos_unc_mm=6.134, median_pos_cor_mm=0.433, gamma_pos=0.92,
                                  median_ang_unc_deg=0.327, median_ang_cor_deg=0.038, gamma_ang=0.88,
                                  sigma_L_over_L=(0.0003, 0.0004, 0.0002), psi_median_deg=0.003,
                                  sigma_delta_deg=0.037, sigma_phi_median_deg=0.168),
}

_FIDUCIAL_DEV_DEG = np.array([2.0, 3.0, 3.0, 4.0])  # last four joints, section 5.1
_MARKERS = MARKER_LAYOUTS


@dataclass(frozen=True)
class ExperimentConfig:
    """Sizes of the two experiments and of the robot's errors.

    ``error_scale`` multiplies the systematic errors of ``finepose.robot.ErrorModel.sample``
    (joint offsets, link length and axis errors, compliance, backlash); about 6 gives seed 001
    A-sim's several-millimetre uncorrected error on the LWR preset (docs/robot.md). Repeatability
    noise is the preset's (LWR 4+: 0.05 mm, seed 001 section 5) and is not scaled.
    """

    n_targets: int
    n_fiducials: int
    n_cartesian: int
    error_scale: float = 6.0
    robot_seed: int = 2021


def default_config(sensor: str) -> ExperimentConfig:
    """Seed 001's sizes: K = 66 with 48 fiducials and J = 1370 for the motion capture (and the
    ideal sensor, whose A-sim row used the same set-up); K = 50 with 16 fiducials and J = 46 for
    the laser tracker."""
    choose("sensor", sensor, SENSOR_NAMES)
    if sensor == "laser-tracker":
        return ExperimentConfig(n_targets=50, n_fiducials=16, n_cartesian=46)
    return ExperimentConfig(n_targets=66, n_fiducials=48, n_cartesian=1370)


def nominal_arm():
    """The controller's model: ``finepose.robot.preset("lwr4-j3-locked")``."""
    from ..robot import preset

    return preset("lwr4-j3-locked")


@dataclass(frozen=True)
class SimulatedRobot:
    """Nominal model (what the controller computes) and error model (where the flange goes)."""

    nominal: object
    errors: object

    def commanded(self, q) -> np.ndarray:
        """``T_base_flange`` the controller believes in, ``(..., 4, 4)``."""
        return self.nominal.forward(q)

    def actual(self, q, rng) -> np.ndarray:
        """``T_base_flange`` actually reached, ``(..., 4, 4)``, with repeatability noise."""
        q = np.asarray(q, dtype=np.float64)
        return self.errors.true_forward(q) @ self.errors.sample_noise(rng, q.shape[:-1])


def simulated_robot(config: ExperimentConfig) -> SimulatedRobot:
    """The experiment's robot: nominal LWR preset and an :class:`finepose.robot.ErrorModel` drawn
    with ``config.error_scale`` from ``config.robot_seed``."""
    from ..robot import ErrorModel

    nom = nominal_arm()
    return SimulatedRobot(nominal=nom, errors=ErrorModel.sample(nom, rng=config.robot_seed, scale=config.error_scale))


def _look_at(position, target) -> np.ndarray:
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    return transform_from(np.column_stack([x, np.cross(z, x), z]), position)


# The sensor stands 1.8 m in front of the robot, looking at the work volume (T_base_sensor).
T_BASE_SENSOR = _look_at([1.8, 0.3, 0.8], [0.3, 0.0, 0.5])
# Marker plate 30 mm above the flange, turned a little (T_flange_plate).
T_FLANGE_PLATE = transform_from_rotvec([0.0, 0.0, 0.3], [0.0, 0.0, 0.03])


def _sample_joints(robot: SimulatedRobot, n: int, rng, margin_deg: float) -> np.ndarray:
    """``n`` joint vectors inside the limits (with a margin), away from the wrist and elbow
    singularities, with the flange above the floor and in front of the sensor."""
    lim = robot.nominal.limits
    m = np.deg2rad(margin_deg)
    out = []
    while sum(len(o) for o in out) < n:
        q = rng.uniform(lim[:, 0] + m, lim[:, 1] - m, size=(4 * n, 6))
        T = robot.nominal.forward(q)
        p = T[:, :3, 3]
        ok = (np.abs(q[:, 4]) > np.deg2rad(15)) & (np.abs(q[:, 2]) > np.deg2rad(15)) & (p[:, 2] > 0.15)
        ok &= p[:, 0] > 0.1  # the side of the robot the sensor sees
        out.append(q[ok])
    return np.concatenate(out)[:n]


def _fiducial_offsets(n_fiducials: int) -> np.ndarray:
    signs = np.array(np.meshgrid(*[[-1.0, 1.0]] * 4, indexing="ij")).reshape(4, -1).T  # (16, 4)
    if n_fiducials == 16:
        levels = [1.0]
    elif n_fiducials == 48:
        levels = [0.5, 1.0, 1.5]
    else:
        raise InputError(f"n_fiducials must be 16 or 48 (seed 001's layouts), got {n_fiducials}")
    dq = np.zeros((16 * len(levels), 6))
    dq[:, 2:] = np.concatenate([signs * lv for lv in levels]) * np.deg2rad(_FIDUCIAL_DEV_DEG)
    return dq


def _measure(robot, sensor: PointSensor, q, markers, rng) -> tuple[np.ndarray, np.ndarray]:
    """Commanded poses ``A`` and measured, re-identified markers ``(n, 3, 3)`` at joints ``q``."""
    A = robot.commanded(q)
    T_sensor_plate = invert(T_BASE_SENSOR) @ robot.actual(q, rng) @ T_FLANGE_PLATE
    P = sensor.measure(apply(T_sensor_plate, markers), rng)
    perm = np.argsort(rng.uniform(size=P.shape[:2]), axis=1)  # the sensor reports markers unordered
    P = np.take_along_axis(P, perm[..., None], axis=1)
    return A, identify_markers(P)


@dataclass(frozen=True)
class RRBCExperiment:
    """Outcome of Experiments 1 and 2 for one sensor model (SI units; ``row()`` converts)."""

    sensor: str
    config: ExperimentConfig
    result: RRBCResult
    lengths: np.ndarray  # (n_poses, 3) marker-pair distances, m
    sigma_L_over_L: np.ndarray  # (3,)
    psi: np.ndarray  # (n_poses,) rad
    delta: np.ndarray  # (n_pairs,) rad
    sigma_phi: np.ndarray  # (J',) rad
    n_solutions: np.ndarray  # (J,)
    T_base_sensor_error: tuple = field(default=(np.nan, np.nan))  # (rad, m) of the solved Y

    def row(self) -> dict:
        """A Table-1-style row with the four metrics, in mm and degrees (the CLI's JSON keys)."""
        r = self.result
        return {
            "sensor": self.sensor,
            "median_pos_unc_mm": float(np.median(r.delta_unc) * 1e3),
            "median_pos_cor_mm": float(np.median(r.delta_cor) * 1e3),
            "gamma_pos": float(r.gamma_pos),
            "median_ang_unc_deg": float(np.rad2deg(np.median(r.rho_unc))),
            "median_ang_cor_deg": float(np.rad2deg(np.median(r.rho_cor))),
            "gamma_ang": float(r.gamma_ang),
            "sigma_L_over_L": [float(v) for v in self.sigma_L_over_L],
            "psi_median_deg": float(np.rad2deg(np.median(self.psi))),
            "sigma_delta_deg": float(np.rad2deg(np.std(self.delta, ddof=1))),
            "sigma_phi_median_deg": float(np.rad2deg(np.median(self.sigma_phi))),
        }


def run_rrbc_experiment(sensor: str = "laser-tracker", *, seed=0, config: ExperimentConfig | None = None,
                        sensor_override: PointSensor | None = None) -> RRBCExperiment:
    """Run seed 001 Experiments 1 and 2 on the twin for one sensor model.

    Parameters
    ----------
    sensor : {"ideal", "laser-tracker", "motion-capture"}
        Sensor model (:func:`finepose.sim.sensors.sensor_model`).
    seed : int or Generator
        Seed of the poses, noise and marker order (the robot's error has its own fixed seed,
        ``config.robot_seed``, so every sensor sees the same arm).
    config : ExperimentConfig, optional
        Sizes; :func:`default_config` by default.
    sensor_override : PointSensor, optional
        Use this sensor model instead of the named preset (the name is kept as a label).
    """
    choose("sensor", sensor, SENSOR_NAMES)
    cfg = default_config(sensor) if config is None else config
    rng = as_rng(seed)
    robot = simulated_robot(cfg)
    sen = sensor_model(sensor) if sensor_override is None else sensor_override
    markers = _MARKERS[sensor]

    # ---- Experiment 1
    dq = _fiducial_offsets(cfg.n_fiducials)
    q_t = _sample_joints(robot, cfg.n_targets, rng, margin_deg=10.0)
    q_f = (q_t[:, None, :] + dq).reshape(-1, 6)
    neighbours = np.arange(q_f.shape[0]).reshape(cfg.n_targets, cfg.n_fiducials)
    A_t, P_t = _measure(robot, sen, q_t, markers, rng)
    A_f, P_f = _measure(robot, sen, q_f, markers, rng)
    B_t, B_f = pose_from_markers(P_t), pose_from_markers(P_f)
    model = RRBC.fit(A_f, B_f, q_f, method="shah")
    result = model.evaluate(A_t, B_t, q_t, neighbours=neighbours)

    P_all = np.concatenate([P_t, P_f])
    dist = distance_metric(P_all)
    psi = psi_metric(P_all)
    pairs = np.stack([np.repeat(np.arange(cfg.n_targets), cfg.n_fiducials), cfg.n_targets + neighbours.ravel()], axis=1)
    A_all = np.concatenate([A_t, A_f])
    B_all = np.concatenate([B_t, B_f])
    dlt = delta_metric(A_all, B_all, pairs)

    # ---- Experiment 2
    q_c = _sample_joints(robot, 3 * cfg.n_cartesian + 20, rng, margin_deg=5.0)
    Q = robot.nominal.inverse(robot.nominal.forward(q_c))  # (n, 8, 6), NaN rows invalid
    valid = ~np.isnan(Q).any(axis=-1)
    keep = np.nonzero(valid.sum(axis=1) >= 4)[0][: cfg.n_cartesian]
    Q, valid = Q[keep], valid[keep]
    R_B = np.full(Q.shape[:2] + (3, 3), np.nan)
    _, P_b = _measure(robot, sen, Q[valid], markers, rng)
    R_B[valid] = pose_from_markers(P_b)[:, :3, :3]
    phi = phi_metric(R_B, valid, min_solutions=4)

    Y_err = (float(np.linalg.norm(model.Y[:3, :3] - T_BASE_SENSOR[:3, :3])),
             float(np.linalg.norm(model.Y[:3, 3] - T_BASE_SENSOR[:3, 3])))
    return RRBCExperiment(sensor=sensor, config=cfg, result=result, lengths=dist.lengths,
                          sigma_L_over_L=dist.ratio, psi=psi.psi, delta=dlt.delta,
                          sigma_phi=phi.sigma_phi, n_solutions=phi.n_solutions, T_base_sensor_error=Y_err)


def simulate_pose_table(sensor: str = "laser-tracker", *, seed=0, n_targets: int = 5, n_fiducials: int = 16,
                        n_cartesian: int = 5):
    """A small simulated data set in the pose-CSV layout (:mod:`finepose.compensation.io`).

    Targets and their fiducials (Experiment 1) and all valid IK branches of ``n_cartesian``
    Cartesian poses (Experiment 2), with the markers as the sensor reports them (unordered).
    """
    from ..compensation.io import PoseTable

    cfg = ExperimentConfig(n_targets=n_targets, n_fiducials=n_fiducials, n_cartesian=n_cartesian)
    rng = as_rng(seed)
    robot = simulated_robot(cfg)
    sen = sensor_model(sensor)
    markers = _MARKERS[sensor]
    q_t = _sample_joints(robot, n_targets, rng, margin_deg=10.0)
    q_f = (q_t[:, None, :] + _fiducial_offsets(n_fiducials)).reshape(-1, 6)
    q_c = _sample_joints(robot, 3 * n_cartesian + 20, rng, margin_deg=5.0)
    Q = robot.nominal.inverse(robot.nominal.forward(q_c))
    valid = ~np.isnan(Q).any(axis=-1)
    keep = np.nonzero(valid.sum(axis=1) >= 4)[0][:n_cartesian]
    q_b = Q[keep][valid[keep]]
    g_b = np.repeat(np.arange(len(keep)), valid[keep].sum(axis=1))
    q = np.concatenate([q_t, q_f, q_b])
    role = np.array(["target"] * len(q_t) + ["fiducial"] * len(q_f) + ["branch"] * len(q_b))
    group = np.concatenate([np.arange(n_targets), np.repeat(np.arange(n_targets), n_fiducials), g_b])
    T_sensor_plate = invert(T_BASE_SENSOR) @ robot.actual(q, rng) @ T_FLANGE_PLATE
    P = sen.measure(apply(T_sensor_plate, markers), rng)
    perm = np.argsort(rng.uniform(size=P.shape[:2]), axis=1)
    P = np.take_along_axis(P, perm[..., None], axis=1)
    return PoseTable(pose=np.arange(len(q)), role=role, group=group, q=q, markers=P)
