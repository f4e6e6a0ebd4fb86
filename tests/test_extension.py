"""A fourth controller and a new rig sensor set, written in this file alone, run through the
simulation, the virtual rig, Monte-Carlo and the tuner (docs/architecture.md, "To add …")."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phajax
from phajax import controllers
from phajax.case import case_file
from phajax.controllers import Controller, no_state_init
from phajax.rig import sensors as rig_sensors
from phajax.signals import ControlOutput, Measurement


# --- a toy fourth controller: RNC's law with its two gains renamed, and a barrier-free contract ---
class ToyGains(NamedTuple):
    kp: jnp.ndarray  # [1/s²]
    kd: jnp.ndarray  # [1/s]
    h1: jnp.ndarray
    h2: jnp.ndarray


def toy_law(g: ToyGains, c, state, meas, ref, est) -> ControlOutput:
    e1, e2 = meas.y - ref.yd, meas.v - ref.yd1
    bracket = (-g.kp * e1 - g.kd * e2 + c.a1 * c.b2 * c.inv_b3 * meas.v + ref.yd2 - est.d1_hat
               - c.a1 * c.inv_b3 * est.d2_hat)
    return ControlOutput(u=c.b3 * c.inv_a1 * c.inv_b1 * bracket, parts={"e2": e2}, barrier_ratio=None, state_dot=())


def toy_preset() -> ToyGains:
    f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    return ToyGains(kp=f(2e6), kd=f(1.5e5), h1=f(5e5), h2=f(1e6))


TOY = Controller(name="toy", gains_type=ToyGains, init=no_state_init, law=toy_law, preset=toy_preset,
                 description="RNC's law under other names (test)")


# --- a toy sensor set: exact position, velocity and load pressure, no noise, no filters ---
def _exact(xs):
    return Measurement(y=xs.x1, v=xs.x2, dp=xs.p1 - xs.p2)


EXACT = rig_sensors.SensorSet(
    name="exact",
    prepare=lambda sp, Ts: (),
    init=lambda sp, consts, xs0, key, Ts, filtered: ((), _exact(xs0)),
    measure=lambda sp, consts, st, xs, k, key, Ts, filtered: (_exact(xs), ()),
)


@pytest.fixture
def toy():
    controllers.register(TOY)
    rig_sensors.register(EXACT)
    yield
    controllers.unregister("toy")
    rig_sensors.unregister("exact")


def _short(lc, T=0.3):
    return dataclasses.replace(lc.config, T=T, window=(0.0, T))


def test_a_fourth_controller_runs_like_the_law_it_copies(toy):
    """The toy law is RNC's under other names: the loop must give RNC's numbers to the last bit."""
    rnc = phajax.paper_case("rnc")
    toy_case = dataclasses.replace(rnc.case, gains=ToyGains(*rnc.case.gains))
    cfg = _short(rnc)
    a = phajax.simulate(rnc.case, cfg).metrics
    b = phajax.simulate(toy_case, cfg).metrics
    assert not b.has_barrier and float(b.ise) > 0
    for k in ("max_abs_e1", "ise", "itae", "max_abs_u", "peak_abs_e1"):
        assert float(getattr(a, k)) == float(getattr(b, k)), k
    # the registry makes it a case-file kind and a CLI choice
    assert controllers.get("toy") is TOY and "toy" in phajax.CONTROLLERS


def test_a_fourth_controller_through_montecarlo(toy):
    rnc = phajax.paper_case("rnc")
    case = dataclasses.replace(rnc.case, gains=ToyGains(*rnc.case.gains))
    unc = {"m": {"dist": "uniform", "low": 6.4, "high": 9.6}, "seed": 3}
    s_toy = phajax.montecarlo(case, unc, 16, config=_short(rnc), chunk=8)
    s_rnc = phajax.montecarlo(rnc.case, unc, 16, config=_short(rnc), chunk=8)
    assert s_toy["controller"] == "toy" and s_toy["samples"] == 16
    np.testing.assert_array_equal(s_toy["samples_arrays"]["ise_mm2s"], s_rnc["samples_arrays"]["ise_mm2s"])
    assert "barrier_breached" not in s_toy["samples_arrays"]


def test_a_new_sensor_set_on_the_rig(toy):
    """Exact sensors change what the controller sees: no quantisation, no noise, no filter lag."""
    from phajax.rig import RigCase, RigConfig, simulate_rig

    lc = phajax.load_case(case_file("rig_case1"))
    T = 0.3
    cfg_std = dataclasses.replace(lc.rig.config, T=T, window=(0.0, T))
    cfg_exact = dataclasses.replace(cfg_std, sensors="exact")
    case = RigCase(lc.case, lc.rig.params)
    key = jax.random.PRNGKey(1)
    std = simulate_rig(case, cfg_std, key)
    ex = simulate_rig(case, cfg_exact, key)
    # the exact set reports the true states: measured minus true is zero to rounding
    np.testing.assert_allclose(np.asarray(ex.trajectory.rig.y_meas), np.asarray(ex.trajectory.y), rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(ex.trajectory.rig.v_meas), np.asarray(ex.trajectory.v), rtol=0, atol=0)
    # and the standard set does not (encoder steps, filtered velocity)
    assert float(np.max(np.abs(np.asarray(std.trajectory.rig.v_meas) - np.asarray(std.trajectory.v)))) > 1e-6
    with pytest.raises(ValueError, match="rig.sensors"):
        RigConfig(sensors="nope")


@pytest.mark.slow  # 37 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_a_fourth_controller_through_the_tuner(toy, tmp_path):
    """Two tuner steps on the toy law: the validation cost must not rise and the gains must move."""
    from phajax.case import LoadedCase
    from tuning.objective import Objective
    from tuning.optimize import Settings, tune
    from tuning.parameterisation import Parameterisation

    rnc = phajax.paper_case("rnc")
    start = ToyGains(*(g * f for g, f in zip(rnc.case.gains, (0.3, 0.3, 1.0, 1.0))))
    case = dataclasses.replace(rnc.case, gains=start)
    lc = LoadedCase(case, _short(rnc, 0.2), "toy",
                    raw={"uncertainty": {"m": {"dist": "uniform", "low": 7.0, "high": 9.0}}, "toy": "extension test"})
    s = Settings(steps=2, samples=2, val_samples=2)
    r = tune(lc, Parameterisation("toy"), Objective(), s, tmp_path)
    pr = r["train"]
    g1 = Parameterisation("toy").to_gains(r["best_theta"], pr.kb, pr.e1_0)
    assert type(g1) is ToyGains
    assert float(g1.kp) != float(start.kp)
    assert r["best_val"] <= r["history"][0]["val_cost"]
