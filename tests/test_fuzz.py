"""Fuzzing every file reader and every CLI command's argument handling (hypothesis).

Each reader gets a valid seed file, mutated by byte edits (flips, random and non-UTF-8
bytes, insertions, deletions, duplicated ranges and lines, truncation) and by edits that
know the format (a number replaced by an extreme or wrong-typed value, a key misspelt,
a JSON/TOML tree with values replaced, keys deleted or added). A reader may accept a
mutant or raise a ``finepose.errors`` exception; anything else is a bug. The CLI fuzz
builds argument vectors from each command's grammar with extreme values and fuzzed or
missing files; every run must end with exit 0, or exit 2 and one line on stderr (argparse's
own usage errors also exit 2), never a traceback.

Default suite: a few dozen mutations per reader (seconds). ``-m slow``: ``FUZZ_SLOW``
(2 500) mutations per reader and 2 500 CLI argument vectors; the counts are printed.
"""

from __future__ import annotations

import contextlib
from collections import Counter
import copy
import io
import json
import os
import re
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from finepose.errors import FineposeError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
FUZZ_DEFAULT = int(os.environ.get("FINEPOSE_FUZZ_DEFAULT", "30"))
FUZZ_SLOW = int(os.environ.get("FINEPOSE_FUZZ_SLOW", "2500"))
MAX_SECONDS = 5.0  # no mutant may keep a reader busy longer than this

INTERESTING = ["0", "-1", "1", "2.5", "1e300", "-1e300", "1e8", "1e9", "1000", "0.001", "nan", "inf", "-inf",
               "1e-300", "99999999999999999999999", "true", '"x"', "[]", "{}", "[1, 2]", "null", '""', "-0.0",
               "3", "200", "1e6"]
INTERESTING_VALUES = [0, -1, 1, 2.5, 1e300, -1e300, 10**30, 1e9, 1e8, 0.001, "x", "", [], {}, [1, 2], True, None,
                      [[0.0] * 3] * 3, 1e-300, "DICT_5X5_100", [0.0] * 5000, -0.0, 1000]
_NUM = re.compile(rb"[-+]?\d+\.?\d*(?:[eE][-+]?\d+)?")
_WORD = re.compile(rb"[A-Za-z_][A-Za-z_0-9]*")


# --------------------------------------------------------------------------- mutations
def _typo(draw, word: str) -> str:
    op = draw(st.sampled_from(["drop", "add_s", "swap", "upper"]))
    if op == "drop" and len(word) > 1:
        i = draw(st.integers(0, len(word) - 1))
        return word[:i] + word[i + 1:]
    if op == "swap" and len(word) > 2:
        i = draw(st.integers(0, len(word) - 2))
        return word[:i] + word[i + 1] + word[i] + word[i + 2:]
    if op == "upper":
        return word.upper()
    return word + "s"


def _tree_paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _tree_paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node[:8]):
            yield from _tree_paths(v, prefix + (i,))


def _mutate_tree(draw, tree):
    paths = [p for p in _tree_paths(tree) if p]
    if not paths:
        return tree
    path = draw(st.sampled_from(paths))
    parent = tree
    for k in path[:-1]:
        parent = parent[k]
    key = path[-1]
    op = draw(st.sampled_from(["set", "set", "delete", "rename", "add"]))
    if op == "set":
        parent[key] = copy.deepcopy(draw(st.sampled_from(INTERESTING_VALUES)))
    elif op == "delete":
        del parent[key]
    elif op == "rename" and isinstance(parent, dict):
        parent[_typo(draw, str(key))] = parent.pop(key)
    elif op == "add" and isinstance(parent, dict):
        parent[_typo(draw, str(key))] = copy.deepcopy(draw(st.sampled_from(INTERESTING_VALUES)))
    elif isinstance(parent, list):
        parent.insert(key, copy.deepcopy(draw(st.sampled_from(INTERESTING_VALUES))))
    return tree


def _dump(tree, kind: str) -> bytes | None:
    try:
        if kind == "json":
            return json.dumps(tree).encode()
        import tomli_w

        return tomli_w.dumps(_no_none(tree)).encode()
    except (TypeError, ValueError, OverflowError):
        return None


def _no_none(x):
    if isinstance(x, dict):
        return {k: _no_none(v) for k, v in x.items() if v is not None}
    if isinstance(x, list):
        return [_no_none(v) for v in x if v is not None]
    return x


@st.composite
def mutants(draw, seed: bytes, kind: str):
    """A mutated copy of ``seed`` (bytes); ``kind`` is "json", "toml" or "text"."""
    b = bytearray(seed)
    if kind in ("json", "toml") and draw(st.integers(0, 2)) == 0:
        tree = json.loads(seed) if kind == "json" else tomllib.loads(seed.decode())
        for _ in range(draw(st.integers(1, 3))):
            tree = _mutate_tree(draw, tree)
        out = _dump(tree, kind)
        if out is not None:
            b = bytearray(out)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["flip", "byte", "insert", "delete", "dup", "truncate", "number", "number",
                                   "word", "line"]))
        n = len(b)
        pos = draw(st.integers(0, max(n - 1, 0)))
        if op == "flip" and n:
            b[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "byte" and n:
            b[pos] = draw(st.integers(0, 255))
        elif op == "insert":
            b[pos:pos] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete" and n:
            del b[pos:pos + draw(st.integers(1, 16))]
        elif op == "dup" and n:
            b[pos:pos] = b[pos:pos + draw(st.integers(1, 64))]
        elif op == "truncate":
            del b[pos:]
        elif op == "number":
            nums = list(_NUM.finditer(bytes(b)))
            if nums:
                m = draw(st.sampled_from(nums))
                b[m.start():m.end()] = draw(st.sampled_from(INTERESTING)).encode()
        elif op == "word":
            words = list(_WORD.finditer(bytes(b)))
            if words:
                m = draw(st.sampled_from(words))
                b[m.start():m.end()] = _typo(draw, m.group().decode()).encode()
        elif op == "line":
            lines = bytes(b).splitlines(keepends=True)
            if lines:
                i = draw(st.integers(0, len(lines) - 1))
                k = draw(st.sampled_from([1, 2, 50]))
                b = bytearray(b"".join(lines[: i + 1] + [lines[i]] * k + lines[i + 1:]))
    return bytes(b)


# --------------------------------------------------------------------------- the readers
def _small_model(path: Path) -> Path:
    from finepose.compensation import RRBC
    from finepose.compensation.io import write_model
    from finepose.geometry import matrix_from_rotvec, transform_from

    rng = np.random.default_rng(3)
    J = 3
    X = transform_from(matrix_from_rotvec([0.1, 0.2, 0.3]), [0.01, 0.02, 0.1])
    Y = transform_from(matrix_from_rotvec([0.0, 0.1, -0.2]), [1.0, 0.5, 0.2])
    Lam = np.stack([matrix_from_rotvec(rng.normal(scale=1e-3, size=3)) for _ in range(J)])
    model = RRBC(X=X, Y=Y, q_fiducial=np.radians(rng.uniform(-90, 90, (J, 6))), Lam=Lam,
                 lam=rng.normal(scale=1e-4, size=(J, 3)))
    write_model(path, model, [0, 0, 1], robot="lwr4-j3-locked", command="test", version="0")
    return path


def _seeds(tmp: Path) -> dict:
    """name -> (seed bytes, suffix, kind, reader)."""
    from finepose.camera import CameraRig, Detections, two_camera_rig
    from finepose.camera.calibrate import CharucoBoardSpec
    from finepose.compensation.io import read_model, read_pose_csv
    from finepose.robot import preset
    from finepose.robot.presets import load_arm, save_arm
    from finepose.sample import load_markers
    from finepose.sample.io import read_fiducials, read_measurement_points, read_points, read_vectors
    from finepose.sim.scene import default_scene_path, load_scene_config

    rig = two_camera_rig()
    rig.save(tmp / "rig.json")
    save_arm(preset("tx2-60l"), tmp / "arm.toml")
    csv_lines = (EXAMPLES / "rrbc" / "poses_laser_tracker.csv").read_bytes().splitlines(keepends=True)
    csv = b"".join([ln for ln in csv_lines if ln.startswith(b"#")][:2]
                   + [ln for ln in csv_lines if not ln.startswith(b"#")][:10])
    points = (EXAMPLES / "plate_reference.txt").read_bytes()

    def detections(p):
        Detections.load(p).for_rig(rig)

    def board(p):
        CharucoBoardSpec.load(p).corners_board

    return {
        "scene": (default_scene_path().read_bytes(), ".toml", "toml", load_scene_config),
        "rig.toml": ((EXAMPLES / "rig_two_camera.toml").read_bytes(), ".toml", "toml", CameraRig.load),
        "rig.json": ((tmp / "rig.json").read_bytes(), ".json", "json", CameraRig.load),
        "arm": ((tmp / "arm.toml").read_bytes(), ".toml", "toml", load_arm),
        "board": ((EXAMPLES / "board.toml").read_bytes(), ".toml", "toml", board),
        "detections": ((EXAMPLES / "detections_two_camera.json").read_bytes(), ".json", "json", detections),
        "rrbc-model": (_small_model(tmp / "model.json").read_bytes(), ".json", "json", read_model),
        "pose-csv": (csv, ".csv", "text", read_pose_csv),
        "points.txt": (points, ".txt", "text", read_points),
        "points.csv": (points.replace(b" ", b","), ".csv", "text", read_points),
        "points.xyz": ((EXAMPLES / "plate_measured.txt").read_bytes(), ".xyz", "text", load_markers),
        "fiducial": ((EXAMPLES / "plate.fiducial").read_bytes(), ".fiducial", "text", read_fiducials),
        "measurement": ((EXAMPLES / "plate.measurement").read_bytes(), ".measurement", "text",
                        read_measurement_points),
        "vecs": ((EXAMPLES / "plate.vecs").read_bytes(), ".vecs", "text", read_vectors),
    }


READERS = ["scene", "rig.toml", "rig.json", "arm", "board", "detections", "rrbc-model", "pose-csv", "points.txt",
           "points.csv", "points.xyz", "fiducial", "measurement", "vecs"]


def fuzz_reader(name: str, n: int, tmp: Path) -> dict:
    """Run ``n`` mutants through one reader; returns counts and the escaped exceptions."""
    seed, suffix, kind, reader = _seeds(tmp)[name]
    reader(_write(tmp / f"seed{suffix}", seed))  # the seed itself is valid
    stats = {"mutations": 0, "accepted": 0, "refused": 0, "escaped": [], "max_s": 0.0}

    @settings(max_examples=n, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(mutants(seed, kind))
    def run(data):
        p = _write(tmp / f"mutant{suffix}", data)
        t0 = time.process_time()
        try:
            reader(p)
            stats["accepted"] += 1
        except FineposeError:
            stats["refused"] += 1
        except Exception as exc:  # noqa: BLE001 - the point: anything else is a bug
            stats["escaped"].append((type(exc).__name__, str(exc)[:200], data[:300]))
        stats["max_s"] = max(stats["max_s"], time.process_time() - t0)
        stats["mutations"] += 1

    run()
    return stats


def _write(p: Path, data: bytes) -> Path:
    p.write_bytes(data)
    return p


def _report(name, s):
    print(f"fuzz {name:<12} {s['mutations']:>5} mutations: {s['accepted']:>5} accepted, {s['refused']:>5} refused "
          f"with a finepose error, {len(s['escaped'])} escaped; slowest {s['max_s'] * 1e3:.0f} ms CPU"
          + (f"; escaped: {dict(Counter(e[0] for e in s['escaped']))}" if s["escaped"] else ""))


@pytest.mark.parametrize("name", READERS)
def test_reader_fuzz(name, tmp_path):
    s = fuzz_reader(name, FUZZ_DEFAULT, tmp_path)
    _report(name, s)
    assert not s["escaped"], s["escaped"][:3]
    assert s["max_s"] < MAX_SECONDS
    assert s["refused"] > 0  # the mutations do reach the checks


@pytest.mark.slow
@pytest.mark.parametrize("name", READERS)
def test_reader_fuzz_long(name, tmp_path):
    s = fuzz_reader(name, FUZZ_SLOW, tmp_path)
    _report(name, s)
    assert s["mutations"] >= FUZZ_SLOW * 0.95  # hypothesis may stop early only when it ran out of inputs
    assert not s["escaped"], s["escaped"][:3]
    assert s["max_s"] < MAX_SECONDS


# --------------------------------------------------------------------------- the CLI
NUMS = ["0", "-1", "1", "2.5", "1e300", "-1e300", "nan", "inf", "1e-300", "abc", "99999999999999999999",
        "0.05", "10", "-0", "0.5", "3", "20", "1e-6"]
INTS = ["0", "1", "-3", "99999999999999999999999", "1.5", "x", "4294967296", "7"]
STRS = ["", "x", "cam0", "cam1", "tx2-60l", "lwr4-j3-locked", "nope", "\u00e9", "a" * 300, "-", "--json"]


class _Reached(Exception):
    """A stub of long work was called: the arguments passed every check."""


def _cli_files(tmp: Path) -> dict:
    import cv2

    seeds = _seeds(tmp)
    files = {}
    for name, (seed, suffix, _kind, _reader) in seeds.items():
        files[name] = _write(tmp / f"cli-{name}{suffix}", seed)
    files["missing"] = tmp / "does-not-exist.txt"
    files["folder"] = tmp
    files["binary"] = _write(tmp / "binary.txt", bytes(range(256)) * 4)
    img = np.zeros((48, 64), np.uint8)
    cv2.circle(img, (32, 24), 8, 255, -1)
    cv2.imwrite(str(tmp / "img.png"), img)
    files["image"] = tmp / "img.png"
    (tmp / "cams" / "cam0").mkdir(parents=True)
    cv2.imwrite(str(tmp / "cams" / "cam0" / "a.png"), img)
    files["camdir"] = tmp / "cams"
    return files


def _grammar(f: dict, tmp: Path) -> dict:
    """command words -> (positional choices, {option: value choices or None for a flag})."""
    any_file = list(f.values())
    pts = [f["points.txt"], f["points.csv"], f["points.xyz"], f["fiducial"]]
    out = [str(tmp / "out" / "x.json"), str(tmp / "o.toml"), str(tmp), str(tmp / "missing-dir" / "a.json")]
    outdir = [str(tmp / "demo-out"), str(f["points.txt"]), str(tmp / "figs")]
    rigs = [str(f["rig.toml"]), str(f["rig.json"]), "preset:seed000-pair", "preset:nope"]
    return {
        ("register",): ([pts + any_file, pts + any_file], {"--tolerance-mm": NUMS, "--json": None}),
        ("layout",): ([pts + any_file], {"--tolerance-mm": NUMS, "--fle-um": NUMS, "--json": None,
                                         "--target": ["1,2,3", "1e300,0,0", "nan,1,2", "1,2", "x", ""]}),
        ("rrbc", "fit"): ([[f["pose-csv"]] + any_file], {"--out": out, "--robot": STRS, "--method": ["shah", "x"],
                                                        "--min-gap-mm": NUMS, "--json": None}),
        ("rrbc", "correct"): ([[f["rrbc-model"]] + any_file, [f["pose-csv"]] + any_file],
                              {"--min-gap-mm": NUMS, "--json": None}),
        ("rrbc", "simulate"): ([], {"--sensor": ["ideal", "all", "x"], "--seed": INTS, "--json": None,
                                    "--figures": outdir}),
        ("metrics",): ([[f["pose-csv"]] + any_file], {"--robot": STRS, "--min-gap-mm": NUMS, "--json": None}),
        ("robot", "presets"): ([], {"--json": None}),
        ("robot", "fk"): ([NUMS] * 6, {"--arm": STRS + [str(f["arm"]), str(f["binary"])], "--json": None}),
        ("robot", "ik"): ([NUMS] * 6, {"--arm": STRS + [str(f["arm"])], "--json": None,
                                       "--near-deg": [" ".join(["0"] * 6), "1e300 0 0 0 0 0", "nan 0 0 0 0 0"]}),
        ("robot", "export"): ([out], {"--arm": STRS + [str(f["arm"])]}),
        ("rig", "show"): ([rigs + any_file], {"--json": None}),
        ("triangulate",): ([rigs + any_file, [f["detections"]] + any_file],
                           {"--max-epipolar-px": NUMS, "--sigma-px": NUMS, "--json": None}),
        ("detect",): ([[f["image"]] + any_file], {"--json": None, "--rig": rigs, "--camera": STRS,
                                                 "--ring-ratio": NUMS, "--no-bias-correction": None}),
        ("calibrate", "intrinsics"): ([[f["image"]] + any_file], {"--board": [str(f["board"])] + [str(x) for x in any_file],
                                                                 "--name": STRS, "--output": out, "--json": None}),
        ("calibrate", "rig"): ([[f["camdir"]] + any_file], {"--board": [str(f["board"]), str(f["missing"])],
                                                           "--reference": STRS, "--output": out, "--json": None}),
        ("demo",): ([], {"--out": outdir, "--rig": ["two-camera", "six-camera", "x"], "--quick": None,
                         "--images": None, "--seed": INTS, "--scene": [str(f["scene"])] + [str(x) for x in any_file],
                         "--json": None, "--no-report": None}),
    }


@st.composite
def argvs(draw, grammar: dict):
    words = draw(st.sampled_from(sorted(grammar)))
    positional, options = grammar[words]
    argv = list(words)
    n_pos = len(positional) + draw(st.sampled_from([0, 0, 0, 0, 0, 0, -1, 1]))
    for i in range(max(n_pos, 0)):
        choices = positional[min(i, len(positional) - 1)] if positional else STRS
        argv.append(str(draw(st.sampled_from(choices))))
    for opt in draw(st.lists(st.sampled_from(sorted(options)), max_size=4, unique=True)) if options else []:
        argv.append(opt)
        if options[opt] is not None:
            v = str(draw(st.sampled_from(options[opt])))
            argv.extend(v.split(" ") if opt == "--near-deg" else [v])
    return argv


def fuzz_cli(n: int, tmp: Path, monkeypatch) -> dict:
    from finepose.cli import main

    def reached(*a, **k):
        raise _Reached()

    monkeypatch.setattr("finepose.experiments.iso_cube.run_demo", reached)
    monkeypatch.setattr("finepose.experiments.rrbc.run_rrbc_experiment", reached)
    grammar = _grammar(_cli_files(tmp), tmp)
    stats = {"runs": 0, "ok": 0, "refused": 0, "argparse": 0, "reached": 0, "escaped": [], "bad_message": [],
             "max_s": 0.0}

    @settings(max_examples=n, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(argvs(grammar))
    def run(argv):
        err, out = io.StringIO(), io.StringIO()
        t0 = time.process_time()
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                rc = main(argv)
        except _Reached:
            stats["reached"] += 1
            rc = None
        except SystemExit as exc:  # argparse usage error: one line, exit 2 (finepose.cli._Parser)
            rc = None
            stats["argparse"] += 1
            if exc.code != 2:
                stats["escaped"].append(("SystemExit", str(exc.code), argv))
            lines = err.getvalue().strip().splitlines()
            if len(lines) != 1 or "error:" not in lines[0]:
                stats["bad_message"].append((exc.code, err.getvalue()[-300:], argv))
        except Exception as exc:  # noqa: BLE001
            rc = None
            stats["escaped"].append((type(exc).__name__, str(exc)[:200], argv))
        stats["max_s"] = max(stats["max_s"], time.process_time() - t0)
        stats["runs"] += 1
        if rc == 0:
            stats["ok"] += 1
        elif rc is not None:
            stats["refused"] += 1
            lines = err.getvalue().strip().splitlines()
            if rc != 2 or len(lines) != 1 or "error:" not in lines[0]:
                stats["bad_message"].append((rc, err.getvalue()[-300:], argv))

    run()
    return stats


def _report_cli(s):
    print(f"fuzz CLI {s['runs']} argument vectors: {s['ok']} exit 0, {s['refused']} exit 2 with one line, "
          f"{s['argparse']} argparse usage errors, {s['reached']} reached the (stubbed) long work, "
          f"{len(s['escaped'])} escaped, {len(s['bad_message'])} bad messages; slowest {s['max_s']:.2f} s CPU"
          + (f"; escaped: {dict(Counter(e[0] for e in s['escaped']))}" if s["escaped"] else ""))


def test_cli_fuzz(tmp_path, monkeypatch):
    s = fuzz_cli(30, tmp_path, monkeypatch)
    _report_cli(s)
    assert not s["escaped"], s["escaped"][:3]
    assert not s["bad_message"], s["bad_message"][:3]


@pytest.mark.slow
def test_cli_fuzz_long(tmp_path, monkeypatch):
    s = fuzz_cli(FUZZ_SLOW, tmp_path, monkeypatch)
    _report_cli(s)
    assert not s["escaped"], s["escaped"][:3]
    assert not s["bad_message"], s["bad_message"][:3]
