"""kernels.idm against SUMO's IDM car following (optional extra ``peers``; make test-all): a follower behind a
leader that brakes at -4 m/s^2 from 25 to 10 m/s and accelerates back, SUMO's Euler update on both sides."""

import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jaxdrive.kernels import idm

DT = 0.1
DRIVER = dict(v0=30.0, T=1.5, s0=2.0, a=1.5, b=2.0, delta=4.0)
LENGTH = 5.0


def _sumo_run(tmp_path, seconds=40.0):
    """(leader front position, leader speed, follower front position, follower speed) per step from SUMO."""
    sumo = pytest.importorskip("sumo")
    traci = pytest.importorskip("traci")
    binary = lambda name: os.path.join(sumo.SUMO_HOME, "bin", name)
    (tmp_path / "n.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/><node id="b" x="5000" y="0"/></nodes>')
    (tmp_path / "e.edg.xml").write_text('<edges><edge id="ab" from="a" to="b" numLanes="1" speed="50"/></edges>')
    subprocess.run([binary("netconvert"), "-n", str(tmp_path / "n.nod.xml"), "-e", str(tmp_path / "e.edg.xml"),
                    "-o", str(tmp_path / "net.xml"), "--no-warnings"], check=True, capture_output=True, timeout=600)
    d = DRIVER
    (tmp_path / "r.rou.xml").write_text(f'''<routes>
<vType id="f" carFollowModel="IDM" accel="{d['a']}" decel="{d['b']}" emergencyDecel="9" tau="{d['T']}"
 minGap="{d['s0']}" length="{LENGTH}" maxSpeed="{d['v0']}" speedFactor="1" speedDev="0" delta="{d['delta']}"/>
<vType id="l" carFollowModel="IDM" accel="5" decel="5" emergencyDecel="9" length="{LENGTH}" maxSpeed="50"
 speedFactor="1" speedDev="0"/>
<route id="r" edges="ab"/>
<vehicle id="lead" type="l" route="r" depart="0" departPos="100" departSpeed="25"/>
<vehicle id="fol" type="f" route="r" depart="0" departPos="40" departSpeed="25"/>
</routes>''')
    traci.start([binary("sumo"), "-n", str(tmp_path / "net.xml"), "-r", str(tmp_path / "r.rou.xml"),
                 "--step-length", str(DT), "--no-step-log", "--no-warnings"])
    try:
        traci.simulationStep()
        traci.vehicle.setSpeedMode("lead", 0)
        rows, v_cmd = [], 25.0
        for k in range(int(seconds / DT)):
            t = k * DT
            rows.append((traci.vehicle.getLanePosition("lead"), traci.vehicle.getSpeed("lead"),
                         traci.vehicle.getLanePosition("fol"), traci.vehicle.getSpeed("fol")))
            v_cmd = 25.0 if t < 5 else (max(10.0, v_cmd - 4.0 * DT) if t < 20 else min(25.0, v_cmd + 2.0 * DT))
            traci.vehicle.setSpeed("lead", v_cmd)
            traci.simulationStep()
    finally:
        traci.close()
    return np.asarray(rows)


@pytest.mark.slow
def test_idm_matches_sumo_behind_a_braking_leader(tmp_path):
    rows = _sumo_run(tmp_path)
    xl, vl, xf, vf = rows.T
    assert vl.min() == pytest.approx(10.0) and vl[-1] == pytest.approx(25.0)  # the leader did brake and recover
    for dtype, tol_v, tol_x in ((jnp.float32, 4e-6, 2e-5), (jnp.float64, 1e-10, 1e-9)):
        with jax.enable_x64(dtype == jnp.float64):
            p = jax.tree.map(lambda a, t=dtype: jnp.asarray(a, t), idm.driver_params("normal", **DRIVER))
            f = jax.jit(lambda v, v_l, g, p=p: idm.idm_accel(v, v_l, g, p))
            x, v = xf[0], vf[0]
            err_v = err_x = 0.0
            for k in range(len(rows) - 1):  # SUMO's Euler step: v' = max(0, v + a dt), x' = x + v' dt
                a = float(f(jnp.asarray(v, dtype), jnp.asarray(vl[k], dtype), jnp.asarray(xl[k] - LENGTH - x, dtype)))
                v = max(0.0, v + a * DT)
                x = x + v * DT
                err_v, err_x = max(err_v, abs(v - vf[k + 1])), max(err_x, abs(x - xf[k + 1]))
            assert err_v < tol_v and err_x < tol_x, (dtype, err_v, err_x)


def test_benchmark_ring_runs_every_requested_vehicle():
    # experiments/bench/sumo.py's SUMO side: all vehicles on the ring from t = 0 (equal work to jaxdrive's count)
    pytest.importorskip("libsumo")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import validate_sumo  # noqa: PLC0415  (an experiments script, not a package module)

    density, lanes, circumference = 15.0, 5, 8000.0
    want = round(density * circumference / 1000.0 * lanes)  # 600 vehicles at 15 veh/km/lane on an 8 km ring
    drivers = [dict(v0=25.0, T=1.2, s0=2.5, a=1.2, b=2.0), dict(v0=32.0, T=1.8, s0=3.0, a=1.8, b=2.5)]
    row = validate_sumo.sumo_row(density, 2.0, 1.0, 0.1, circumference=circumference, n_lanes=lanes,
                                 measure=False, drivers=drivers, insert_all=True)
    assert row["requested"] == want and row["vehicles"] == want and row["vehicles_end"] == want
    assert row["collisions"] == 0
