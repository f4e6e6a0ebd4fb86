"""The scenario tuner's passes split between two XLA host devices (tuning.scenario.Evaluator) give
one device's values bit for bit: cost passes and Jacobians (which run on the first device), populations
(split between the devices) and pools (their chunks dealt to the devices).

Run in a subprocess, because the device count is fixed when JAX starts (the suite's own process
has one host device)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent("""
    import json
    import numpy as np
    import jax
    import phajax
    from phajax import uncertainty as unc
    from tuning import scenario as sc
    from tuning.parameterisation import Parameterisation

    lc = phajax.load_case("phajax/cases/paper_sim_uncertain.toml")
    cfg = phajax.SimConfig(T=0.2, window=(0.1, 0.2))
    param = Parameterisation("spc")
    spec = unc.parse(lc.uncertainty, lc.case)
    devs = jax.local_devices()
    one = sc.Evaluator(lc.case, param, cfg, sc.Settings(), devices=devs[:1])
    two = sc.Evaluator(lc.case, param, cfg, sc.Settings(), devices=devs)
    theta = np.asarray(param.from_gains(lc.case.gains, one.kb, one.e1_0))
    plants = sc.plant_values(spec, 0, np.arange(12))
    pop = theta + 0.1 * np.random.default_rng(0).standard_normal((6, theta.size))
    pool = sc.plant_values(spec, 1, np.arange(70))
    same = {}
    for name, call in {"values": lambda e: e.values(theta, plants),
                       "many": lambda e: e.values_many(pop, plants),
                       "pool": lambda e: e.pool(theta, pool, 32)}.items():
        a, b = call(one), call(two)
        same[name] = all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)
    (va, ja), (vb, jb) = one.jacobian(theta, plants), two.jacobian(theta, plants)
    same["jacobian values"] = all(np.array_equal(va[k], vb[k], equal_nan=True) for k in va)
    same["jacobian"] = all(np.array_equal(ja[k], jb[k]) for k in ja)
    print(json.dumps({"devices": len(devs), "same": same}))
""")


@pytest.mark.slow  # 184 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_two_host_devices_give_the_values_of_one():
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    res = json.loads(out.stdout.strip().splitlines()[-1])
    assert res["devices"] == 2
    assert all(res["same"].values()), res["same"]
