"""Write the example pose CSV files of docs/rrbc.md (fixed seeds; rerun to regenerate).

    python examples/rrbc/make_examples.py

poses_laser_tracker.csv / poses_motion_capture.csv: 6 targets with 16 fiducials each (seed 001
Experiment 1) and every valid IK branch of 6 Cartesian poses (Experiment 2), simulated on the twin.
"""

from pathlib import Path

from finepose.compensation.io import write_pose_csv
from finepose.experiments.rrbc import simulate_pose_table

HERE = Path(__file__).resolve().parent

for sensor, seed in (("laser-tracker", 11), ("motion-capture", 12)):
    table = simulate_pose_table(sensor, seed=seed, n_targets=6, n_fiducials=16, n_cartesian=6)
    path = HERE / f"poses_{sensor.replace('-', '_')}.csv"
    write_pose_csv(path, table, comment=(
        f"finepose RRBC example: simulated {sensor}, seed {seed} (examples/rrbc/make_examples.py)\n"
        "robot lwr4-j3-locked; joints in degrees; markers in mm, sensor frame, unordered per row\n"
        "role: target | fiducial (group = its target) | branch (group = Cartesian pose)"))
    print(f"wrote {path} ({len(table.q)} poses)")
