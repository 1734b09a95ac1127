"""SITL against in-process: the same missions over real processes and UDP, and tlogs people can read.

Five seeds of a short urban-2x3 mission run both ways: the multi-process
SITL (lockstep, so the order of events is the in-process one and the
machine's load does not change the mission) and the in-memory bus. They must
agree on success on every seed and on the mean RMSE within 30 %. A SITL
tlog, read back by ``mavlogdump.py`` with the project dialect, holds the
agents' roll and gimbal commands and the camera detections.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cotrack.config import load_scenario
from cotrack.mavlink.dialect import install_dialect
from missions.runner import run_mission
from missions.sitl import run_sitl

SCENARIO = "urban-2x3"
DURATION = 30.0
SEEDS = range(5)


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    out = {}
    for seed in SEEDS:
        d = tmp_path_factory.mktemp(f"sitl{seed}")
        sitl = run_sitl(SCENARIO, speedup=50.0, duration=DURATION, out=d, seed=seed, base_port=0, forward=None,
                        figures=False, log_level="WARNING", lockstep=True)
        s = load_scenario(SCENARIO, {"mission.seed": seed, "mission.duration_s": DURATION})
        inproc = run_mission(s, None)
        out[seed] = (sitl, inproc, d)
    return out


def test_sitl_and_in_process_agree_over_five_seeds(both):
    for seed, (sitl, inproc, _) in both.items():
        assert sitl["success"] == inproc["success"], f"seed {seed}"
    rmse_sitl = np.mean([b[0]["rmse_m"] for b in both.values()])
    rmse_in = np.mean([b[1]["rmse_m"] for b in both.values()])
    assert abs(rmse_sitl - rmse_in) <= 0.3 * rmse_in, (rmse_sitl, rmse_in)


def test_tlog_holds_commands_and_detections(both, tmp_path):
    _, _, d = both[0]
    mavlogdump = shutil.which("mavlogdump.py") or str(Path(sys.executable).with_name("mavlogdump.py"))
    assert Path(mavlogdump).is_file(), "mavlogdump.py ships with pymavlink"
    target = tmp_path / "v20"
    install_dialect(target)
    # mavlogdump imports pymavlink.dialects.v20.<dialect>: point that package at the installed copy.
    code = ("import runpy, sys, pymavlink.dialects.v20 as v; v.__path__.insert(0, sys.argv[1]); "
            "sys.argv = [sys.argv[2], '--dialect', 'cotrack', '--types', sys.argv[4], sys.argv[3]]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")
    types = "SET_ATTITUDE_TARGET,GIMBAL_MANAGER_SET_PITCHYAW,COTRACK_TARGET_DETECTION"
    r = subprocess.run([sys.executable, "-c", code, str(target), mavlogdump, str(d / "uav_agent.1.tlog"), types],
                       capture_output=True, text=True, timeout=120, env={**os.environ, "MAVLINK20": "1"})
    assert r.returncode == 0, r.stderr
    counts = {t: r.stdout.count(t + " {") for t in types.split(",")}
    frames = DURATION * load_scenario(SCENARIO).camera.rate_hz
    assert counts["COTRACK_TARGET_DETECTION"] >= 0.9 * frames  # one message per frame at least
    assert counts["SET_ATTITUDE_TARGET"] >= DURATION / 0.5 * 0.9  # re-sent every 0.5 s
    assert counts["GIMBAL_MANAGER_SET_PITCHYAW"] > 0
