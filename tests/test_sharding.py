"""Past one machine (docs/architecture.md): a sweep's batch sharded over two forced host
devices gives the same table as one device, for a plain sweep (with fixed
parameters) and for a Monte Carlo run with the EKF in the loop."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import json
    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    from jaxtraj import closed_loop as CL, ekf as E, feedback as FB, montecarlo as MC, pid as PID
    from jaxtraj import plant as Pl, profile as P, sweep

    assert len(jax.local_devices()) == 2, jax.local_devices()

    def peaks(row, fixed):
        p = P.three_stage_split(fixed["T"], 120.0, row["w"], check=False)
        return {"a": P.peak_acceleration(p), "v": P.peaks(p).velocity}

    rows = {"w": np.linspace(0.05, 0.5, 37)}
    fixed = {"T": 2.0}
    two = sweep.run(peaks, rows, fixed, chunk=9, progress=False)
    one = sweep.run(peaks, rows, fixed, chunk=9, progress=False, devices=1)
    out = {"chunk_two": two.chunk, "chunk_one": one.chunk,
           "peaks_equal": bool((two.table == one.table).all().all())}

    d = Pl.discretize(*Pl.state_space(Pl.paper_servo()), 1e-3)
    prof = P.three_stage_split(2.0, 120.0, 0.21)
    cfg = FB.EKFConfig(q=0.0736, P0=jnp.diag(jnp.array([0.0025, 1.0])))

    def kernel(key, row, fixed):
        g = PID.PIDGains(row["kp"], 200.0, 0.2)
        m, est = CL.track(prof, d.Ad, d.Bd, g, FB.ekf(E.Sensor(), 1e-3, cfg), PID.PIDOptions(),
                          CL.LoopOptions(dt=1e-3, n_steps=400), key)
        return {"rms": m.rms_error, "nees": est["nees"], "status": m.status}

    a = MC.run(kernel, np.arange(9), {"kp": [30.0, 50.0]}, chunk=6, progress=False)
    b = MC.run(kernel, np.arange(9), {"kp": [30.0, 50.0]}, chunk=6, progress=False, devices=1)
    out["mc_equal"] = bool(np.allclose(a.table["rms"], b.table["rms"], rtol=1e-12, atol=0)
                           and np.allclose(a.table["nees"], b.table["nees"], rtol=1e-12, atol=0))
    out["mc_rows"] = len(a.table)
    print(json.dumps(out))
""")


def test_sharded_over_two_host_devices_equals_one_device():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    r = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, cwd=ROOT, env=env,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    # the chunk is rounded up to at least 2 rows per device (a 1-row batch compiles differently):
    # 9 -> 12 on two devices (the sharded path was taken), 9 -> 10 on one
    assert out["chunk_two"] == 12 and out["chunk_one"] == 10
    assert out["peaks_equal"] and out["mc_equal"] and out["mc_rows"] == 18
