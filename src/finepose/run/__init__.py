"""Running a plan: the journaled, resumable measurement run behind ``finepose run`` (docs/run.md).

* :mod:`finepose.run.plan` reads ``plan.json`` (the planning issue's stable keys);
* :mod:`finepose.run.journal` is the crash-safe SQLite run journal;
* :mod:`finepose.run.measurement` is the instrument protocol and its backends (twin count, hook);
* :mod:`finepose.run.runner` runs the points (transition, servo, hold, outcome) with the policies;
* :mod:`finepose.run.twin` is the digital twin as a run's world;
* :mod:`finepose.run.results` reads a journal back (``runs show``, ``runs export``).

:func:`start_run` and :func:`resume_run` put them together; everything a resumed run needs is
read back from the journal (plan, scene, configuration, calibration, gauge checks).
"""

from __future__ import annotations

import platform
import sys
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from .. import __version__
from ..errors import InputError, JournalError
from .journal import Journal, check_journal
from .measurement import HookMeasurement, InstrumentResult, Measurement, TwinCount
from .plan import Plan, PlanPoint, plan_from_dict, read_plan
from .runner import JournaledRobot, RunConfig, RunHalted, RunOutcome, StopRequested, execute

__all__ = ["start_run", "resume_run", "open_run", "twin_state_path", "Journal", "check_journal", "RunConfig", "RunOutcome",
           "RunHalted", "StopRequested", "JournaledRobot", "Measurement", "InstrumentResult", "TwinCount",
           "HookMeasurement", "Plan", "PlanPoint", "read_plan", "plan_from_dict", "execute"]


def _software() -> dict:
    import numpy
    import scipy

    return {"finepose": __version__, "python": sys.version.split()[0], "numpy": numpy.__version__,
            "scipy": scipy.__version__, "platform": platform.platform()}


def twin_state_path(journal_path) -> str | None:
    """Where the twin keeps its physical state for the run journaled at ``journal_path``.

    In ``$FINEPOSE_TWIN_STATE_DIR``, else ``/dev/shm`` (memory: it survives a killed process, like a
    robot controller, without the disk metadata writes that would slow the journal's fsyncs),
    else the temporary folder; named after the journal's absolute path."""
    import hashlib
    import os
    import tempfile

    if str(journal_path) == ":memory:":
        return None
    folder = os.environ.get("FINEPOSE_TWIN_STATE_DIR")
    if not folder:
        folder = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()
    key = hashlib.sha256(os.path.abspath(str(journal_path)).encode()).hexdigest()[:16]
    return os.path.join(folder, f"finepose-twin-{key}.json")


def plan_scene(plan: Plan, plan_path=None):
    """The twin scene a plan was made for: its optional ``scene`` key (a path, as the planner wrote
    it: relative to the working folder, or to the plan's folder or one of its parents), or None."""
    name = plan.raw.get("scene")
    if not isinstance(name, str) or not name.endswith(".toml"):
        return None
    p = Path(name)
    candidates = [p] if p.is_absolute() else [Path.cwd() / p]
    if plan_path is not None and not p.is_absolute():
        base = Path(plan_path).resolve().parent
        candidates += [d / p for d in (base, *base.parents)] + [base / p.name, base.parent / p.name]
    for c in candidates:
        if c.is_file():
            return str(c)
    raise InputError(f"the plan was made for scene {name}, which is not found; give it with --scene FILE")


def _instrument(desc: dict, world, journal_path):
    if desc["kind"] == "twin":
        return TwinCount(world, rate_hz=desc.get("rate_hz", 50.0), rng=np.random.default_rng([world.seed, 71]),
                         fail={int(k): int(v) for k, v in desc.get("fail", {}).items()})
    if desc["kind"] == "hook":
        return HookMeasurement(desc["command"], journal_path=str(journal_path), clock=world)
    raise JournalError(f"journal {journal_path}: unknown instrument kind {desc['kind']!r}")


def _world(desc: dict, journal_path, *, load_state: bool, state_path=None):
    from ..sim.scene import SceneConfig
    from .twin import TwinWorld

    if desc.get("kind") != "twin":
        raise JournalError(f"journal {journal_path}: unknown world kind {desc.get('kind')!r}")
    cfg = SceneConfig(data=desc["scene"], source=desc["scene_file"])
    w = TwinWorld(cfg, seed=desc["seed"], state_path=state_path or twin_state_path(journal_path),
                  alignment_uncertainty_m=desc.get("alignment_uncertainty_m", 0.0))
    if load_state:
        w.load_state()
    else:
        w.save_state()
    if desc.get("hardware"):  # finepose run --hardware: the device robot, the twin following it (finepose.hardware)
        from ..hardware import attach_run_hardware

        attach_run_hardware(w, desc["hardware"])
    return w


def _release(world) -> None:
    hw = getattr(world, "hardware", None)
    if hw is not None:
        hw.close()


@contextmanager
def _devices_of(journal: Journal):
    """The block that opens a run's world and executes it (start and resume alike): on any error
    the journal is closed before the error propagates (it stays consistent on disk), and the
    world's devices are released in every case. Set ``.world`` on the yielded holder once opened."""
    held = SimpleNamespace(world=None)
    try:
        yield held
    except BaseException:
        journal.close()
        raise
    finally:
        _release(held.world)


def _execute(journal, plan, world, instrument, config, **kw) -> RunOutcome:
    """:func:`execute`, then drop the twin's saved state once the run has completed (nothing left to resume)."""
    out = execute(journal, plan, world, instrument, config, **kw)
    if out.state == "completed":
        world.discard_state()
    return out


def start_run(plan, journal_path, *, scene_path=None, seed: int = 0, hook: str | None = None,
              config: RunConfig | None = None, twin_instrument: dict | None = None, calibration_overrides=None,
              stop=None, progress=None, argv=None, twin_state_path=None, hardware=None) -> tuple[RunOutcome, Journal]:
    """Start a run of ``plan`` (a path or a :class:`Plan`) in the twin; journal at ``journal_path``.

    ``hardware``: a hardware.toml whose robot takes the moves (the twin follows it; docs/hardware.md).

    Refuses an existing journal. Returns the outcome and the (still open) journal; close it.
    """
    from .twin import twin_scene_config

    plan_path = None if isinstance(plan, Plan) else Path(plan)
    plan = plan if isinstance(plan, Plan) else read_plan(plan)
    config = config or RunConfig()
    if scene_path is None:
        scene_path = plan_scene(plan, plan_path)
    if seed < 0:
        raise InputError(f"--seed must be a non-negative integer, got {seed}")
    scene_cfg = twin_scene_config(scene_path, calibration=calibration_overrides)
    world_desc = {"kind": "twin", "seed": int(seed), "scene_file": scene_cfg.source, "scene": scene_cfg.data,
                  "alignment_uncertainty_m": 0.0}
    if hardware is not None:
        from ..hardware import describe_hardware

        world_desc["hardware"] = describe_hardware(hardware)
    instr_desc = {"kind": "hook", "command": hook} if hook else {"kind": "twin", "rate_hz": 50.0,
                                                                 **(twin_instrument or {})}
    inputs = {"plan": plan.raw, "world": world_desc, "instrument": instr_desc, "run_config": config.to_dict(),
              "software": _software()}
    journal = Journal.create(journal_path, inputs)
    with _devices_of(journal) as held:
        world = held.world = _world(world_desc, journal_path, load_state=False, state_path=twin_state_path)
        instrument = _instrument(instr_desc, world, journal_path)
        journal.world_time = world.now
        journal.init_points([(p.index, k, "pending", None) for k, p in enumerate(plan.points)])
        out = _execute(journal, plan, world, instrument, config, stop=stop, progress=progress, argv=argv)
    return out, journal


def open_run(journal: Journal):
    """Plan, world, instrument and configuration of a journaled run (for resuming it)."""
    plan = plan_from_dict(journal.input("plan"), where=f"journal {journal.path}: plan")
    world = _world(journal.input("world"), journal.path, load_state=True)
    instrument = _instrument(journal.input("instrument"), world, journal.path)
    config = RunConfig.from_dict(journal.input("run_config"))
    return plan, world, instrument, config


def resume_run(journal_path, *, stop=None, progress=None, argv=None,
               changes: dict | None = None) -> tuple[RunOutcome, Journal]:
    """Continue a killed, crashed or stopped run from its journal.

    ``changes`` ({RunConfig field: value}) changes settings from here on (e.g. a policy after a
    halt); the new configuration replaces the journaled one and the change is journaled."""
    if not Path(str(journal_path)).is_file():
        raise JournalError(f"journal {journal_path}: no such file")
    journal = Journal.open(journal_path)
    with _devices_of(journal) as held:
        if not journal.points():
            # killed before the points were recorded: nothing happened yet but the inputs
            plan = plan_from_dict(journal.input("plan"), where=f"journal {journal.path}: plan")
            journal.init_points([(p.index, k, "pending", None) for k, p in enumerate(plan.points)])
        plan, world, instrument, config = open_run(journal)
        held.world = world
        if changes:
            old_cfg = config.to_dict()
            config = RunConfig.from_dict({**old_cfg, **changes})
            journal.set_input("run_config", config.to_dict())
            journal.event("settings_changed", commit=True,
                          changes={k: [old_cfg[k], v] for k, v in changes.items() if old_cfg[k] != v})
        out = _execute(journal, plan, world, instrument, config, resumed=True, stop=stop, progress=progress,
                       argv=argv)
    return out, journal
