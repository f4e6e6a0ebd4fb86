"""Calibrate a rig case from measured runs by gradient: ``phajax calibrate`` (docs/calibration.md).

    phajax calibrate CASE.toml --data RUN.csv [--data RUN2.csv ...] --fit KEY[,KEY...] --out DIR [--open-loop]

The case says how each run was produced: its controller and gains (closed loop: the simulator
replays the same controller on the same reference, and the residual compares the simulated with
the recorded position and pressures), or, with ``--open-loop``, the recorded ``u`` drives the
plant directly (ZOH per sample, as the rig's DAQ holds it). Every run starts from the case's
initial state at t = 0 and is sampled at the case's ``rig.Ts``. All runs share one parameter
vector and are fitted jointly.

The fit is :func:`tuning.lsq.fit`: weighted residuals (each channel divided by its sensor's noise
scale: the encoder's step/√12 for y, ``rig.pressure_noise`` for p1, p2), log space for positive
keys, exact forward-mode Jacobians with the secant fallback.

The simulator is run **without sensor noise** for the fit: the measured run's noise realisation
is unknown, and another one would only add variance; the noiseless run is the one whose residual
against the data is the noise. The pressure sensors' offsets are applied to the simulated
pressures (``rig.pressure_offset.1|2`` can be fitted); the encoder's quantisation is left out of
the simulated y (its rounding error, ≤ step/2, is part of the residual), while in closed loop the
simulated controller still sees a quantised position, as the rig's did.

Keys (``--fit``): a ``[plant]`` key (``m`` or ``plant.m``; it moves the plant and the controller's
nominal model together, as the case file does), ``friction.1`` … ``friction.6``,
``model_mismatch.b1|b2|b3``, ``controller.<gain>`` (e.g. the DOB parameters ``controller.h1``),
``rig.<key>`` for the rig's continuous parameters (:data:`RIG_KEYS`), ``rig.pressure_offset.1|2``,
``initial.y|v|dp``. :func:`keys_of` checks them and says why a key is refused.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from phajax.case import LoadedCase, load, parse, toml_value
from phajax.errors import CaseError
from phajax.rig import RigCase, hydraulics, simulate_rig
from phajax.runs import check_against, read_run
from phajax.simulate import canonical
from phajax.skeleton import rk4_step

from . import lsq

PLANT_KEYS = ("m", "A", "D", "Km", "V01", "V02", "beta_e", "Ct")
FRICTION_FIELDS = ("g1", "g2", "g3", "g4", "g5", "g6")
# rig key -> (group of RigParams, field, log space?, upper bound or None, linear scale)
RIG_KEYS = {
    "motor_tau": ("actuator", "motor_tau", True, None, 1.0),
    "speed_max": ("actuator", "speed_max", True, None, 1.0),
    "cylinder_leak_fraction": ("hydraulics", "cylinder_leak_fraction", True, 1.0, 1.0),
    "p0": ("hydraulics", "p0", True, None, 1.0),
    "p_charge": ("hydraulics", "p_charge", True, None, 1.0),
    "charge_conductance": ("hydraulics", "charge_conductance", True, None, 1.0),
    "p_relief": ("hydraulics", "p_relief", True, None, 1.0),
    "relief_conductance": ("hydraulics", "relief_conductance", True, None, 1.0),
    "spring_stiffness": ("load", "spring_stiffness", True, None, 1.0),
    "spring_compression0": ("load", "spring_compression0", False, None, 1e-3),
    "input_disturbance_gain": ("input_disturbance", "gain", False, None, 1.0),
    "filter_hz": ("sensors", "filter_hz", True, None, 1.0),
    "pressure_offset.1": ("sensors", "pressure_offset1", False, None, 1e4),
    "pressure_offset.2": ("sensors", "pressure_offset2", False, None, 1e4),
}
RIG_REFUSED = {
    "pressure_noise": "a noise level is not a least-squares parameter; fit.json reports each channel's noise estimated from the residual",
    "encoder_step": "a quantiser's step has no gradient (its rounding passes gradients straight through)",
    "pressure_range": "the sensors' full scale clips readings and has no gradient inside the range",
    "u_max": "the drive's range is a specification (the runs are checked against it), not fitted",
    "pressure_offset": "name one sensor: rig.pressure_offset.1 or rig.pressure_offset.2",
    "input_disturbance_window": "name a number, not a window",
}
INITIAL = {"y": ("x1", 1e-3), "v": ("x2", 1e-2), "dp": ("x3", 1e5)}  # field, linear scale [m, m/s, Pa]
LOG_SPAN = 1e3  # default bounds of a log key: start / 1e3 … start · 1e3 (within its physical range)
MODES = ("closed", "open")


class Key(NamedTuple):
    """A fitted key: as the user wrote it, where it lives, how it moves."""

    name: str  # as given in --fit (the key of values and stderr in fit.json)
    kind: str  # "plant", "friction", "mismatch", "gain", "rig", "initial"
    field: str
    group: str  # RigParams group for "rig"; "" otherwise
    log: bool
    lo: float
    hi: float
    scale: float


def _gain_names(loaded: LoadedCase) -> tuple:
    return loaded.case.gains._fields


def allowed_keys(loaded: LoadedCase) -> list:
    return ([*PLANT_KEYS, *(f"friction.{i}" for i in range(1, 7)), "model_mismatch.b1", "model_mismatch.b2",
             "model_mismatch.b3", *(f"controller.{g}" for g in _gain_names(loaded)),
             *(f"rig.{k}" for k in RIG_KEYS), "initial.y", "initial.v", "initial.dp"])


def keys_of(spec: str, loaded: LoadedCase) -> list:
    """Parse ``--fit KEY[,KEY...]`` against the case; a bad key raises :class:`CaseError` naming it."""
    names = [s.strip() for s in spec.split(",")]
    if not spec.strip() or any(not n for n in names):
        raise CaseError(f"--fit {spec!r}: give one or more keys separated by commas, e.g. friction.4,rig.motor_tau")
    seen, out = set(), []
    nyq = 0.5 / loaded.rig.config.Ts
    for n in names:
        k = n[len("plant."):] if n.startswith("plant.") else n
        if k in seen:
            raise CaseError(f"--fit {n}: named twice")
        seen.add(k)
        if k in PLANT_KEYS:
            key = Key(n, "plant", k, "", True, 0.0, math.inf, 1.0)
        elif k.startswith("friction.") and k[len("friction."):] in {str(i) for i in range(1, 7)}:
            key = Key(n, "friction", FRICTION_FIELDS[int(k[-1]) - 1], "", True, 0.0, math.inf, 1.0)
        elif k in ("model_mismatch.b1", "model_mismatch.b2", "model_mismatch.b3"):
            key = Key(n, "mismatch", k.split(".")[1], "", True, 0.0, math.inf, 1.0)
        elif k.startswith("controller."):
            g = k.split(".", 1)[1]
            if g == "kind":
                raise CaseError(f"--fit {n}: not a number (the controller's kind); calibrate fits numeric keys")
            if g not in _gain_names(loaded):
                raise CaseError(f"--fit {n}: not a gain of {loaded.controller}; allowed: "
                                f"{', '.join('controller.' + x for x in _gain_names(loaded))}")
            key = Key(n, "gain", g, "", True, 0.0, math.inf, 1.0)
        elif k.startswith("rig."):
            r = k.split(".", 1)[1]
            if r in RIG_KEYS:
                group, field, log, hi, scale = RIG_KEYS[r]
                if r == "filter_hz":
                    hi = nyq
                key = Key(n, "rig", field, group, log, 0.0 if log else -math.inf, math.inf if hi is None else hi, scale)
            elif r in RIG_REFUSED:
                raise CaseError(f"--fit {n}: not fitted: {RIG_REFUSED[r]}")
            else:
                from phajax.rig.case import KEYS as RIG_CASE_KEYS

                if r in RIG_CASE_KEYS:
                    raise CaseError(f"--fit {n}: not a number to fit (it sets the program: sampling, model or switch); "
                                    f"rig keys that can be fitted: {', '.join('rig.' + x for x in RIG_KEYS)}")
                raise CaseError(f"--fit {n}: unknown key; allowed: {', '.join(allowed_keys(loaded))}")
        elif k.startswith("initial.") and k.split(".", 1)[1] in INITIAL:
            f, scale = INITIAL[k.split(".", 1)[1]]
            key = Key(n, "initial", f, "", False, -math.inf, math.inf, scale)
        else:
            raise CaseError(f"--fit {n}: unknown key; allowed: {', '.join(allowed_keys(loaded))}")
        out.append(key)
    return out


def value_of(rc: RigCase, key: Key) -> float:
    """The case's value of ``key``."""
    c = rc.core
    if key.kind == "plant":
        return float(getattr(c.plant, key.field))
    if key.kind == "friction":
        return float(getattr(c.plant.friction, key.field))
    if key.kind == "mismatch":
        return float(getattr(c.model.mismatch, key.field))
    if key.kind == "gain":
        return float(getattr(c.gains, key.field))
    if key.kind == "rig":
        return float(getattr(getattr(rc.rig, key.group), key.field))
    return float(getattr(c.x0, key.field))


def with_values(rc: RigCase, keys, values) -> RigCase:
    """``rc`` with the keys set to ``values`` (traced scalars welcome): differentiable in them."""
    c = rc.core
    plant, nominal, mm, gains, x0, rig = c.plant, c.model.nominal, c.model.mismatch, c.gains, c.x0, rc.rig
    for key, v in zip(keys, values):
        if key.kind == "plant":  # the plant and the controller's nominal model, as a case file sets both
            plant = plant._replace(**{key.field: v})
            nominal = nominal._replace(**{key.field: v})
        elif key.kind == "friction":
            plant = plant._replace(friction=plant.friction._replace(**{key.field: v}))
            nominal = nominal._replace(friction=nominal.friction._replace(**{key.field: v}))
        elif key.kind == "mismatch":
            mm = mm._replace(**{key.field: v})
        elif key.kind == "gain":
            gains = gains._replace(**{key.field: v})
        elif key.kind == "rig":
            grp = getattr(rig, key.group)
            rig = rig._replace(**{key.group: grp._replace(**{key.field: v})})
        else:
            x0 = x0._replace(**{key.field: v})
    core = dataclasses.replace(c, plant=plant, model=c.model._replace(nominal=nominal, mismatch=mm), gains=gains, x0=x0)
    return RigCase(core, rig)


# --- simulated channels ------------------------------------------------------------------------------


def closed_loop_channels(rc: RigCase, config, key):
    """y (true), p1, p2 (with the sensors' offsets) of the closed loop replayed, noise off."""
    rc = RigCase(rc.core, rc.rig._replace(sensors=rc.rig.sensors._replace(pressure_noise=jnp.zeros(()))))
    tr = simulate_rig(rc, config, key, save=True).trajectory
    s = rc.rig.sensors
    return tr.y, tr.p1 + s.pressure_offset1, tr.p2 + s.pressure_offset2


def open_loop_channels(rc: RigCase, config, u):
    """y, p1 (+ offset), p2 (+ offset) of the rig's plant driven by the recorded ``u`` [V], held per sample.

    The drive sees u saturated at ±u_max and the case's input disturbance, as in the closed loop."""
    rc = canonical(rc)
    p, rig, core = rc.core.plant, rc.rig, rc.core
    Ts, dt, n_sub = config.Ts, config.dt, config.n_sub
    x0_tree = hydraulics.initial_state(p, rig, core.x0.x1, core.x0.x2, core.x0.x3)
    x0, unravel = ravel_pytree(x0_tree)
    idist = rig.input_disturbance

    def sample(x, inp):
        k, uk = inp
        t = k * Ts
        uk = jnp.clip(uk, -rig.actuator.u_max, rig.actuator.u_max)
        on = (t >= idist.t_on) & (t < idist.t_off)
        u_star = uk - jnp.where(on, idist.gain * core.reference(t).yd1, 0.0)

        def f(tt, xv, _r):
            dx = hydraulics.rhs(p, rig, tt, unravel(xv), u_star, plant=config.plant, motor=config.motor_dynamics)
            return ravel_pytree(dx)[0], None

        x_new = jax.lax.fori_loop(0, n_sub, lambda j, xx: rk4_step(f, t + j * dt, xx, dt, (None, None, None))[0], x)
        return x_new, unravel(x)

    n = u.shape[0]
    _, xs = jax.lax.scan(sample, x0, (jnp.arange(n, dtype=x0.dtype), u))
    s = rig.sensors
    return xs.x1, xs.p1 + s.pressure_offset1, xs.p2 + s.pressure_offset2


# --- the problem --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Problem:
    """A calibration: the case, the keys, the runs, and the weighted residual r(values)."""

    loaded: LoadedCase
    keys: list
    runs: list
    mode: str
    scales: dict  # channel -> noise scale [SI]
    configs: list
    rows: list  # per run: list of (channel, n)

    def simulate(self, values):
        """Per run, a dict of simulated channels {y, p1, p2} for the key values."""
        rc0 = RigCase(self.loaded.case, self.loaded.rig.params)
        rc = with_values(rc0, self.keys, [values[i] for i in range(len(self.keys))])
        key = jax.random.PRNGKey(self.loaded.rig.seed)
        out = []
        for run, cfg in zip(self.runs, self.configs):
            if self.mode == "open":
                y, p1, p2 = open_loop_channels(rc, cfg, jnp.asarray(run.u))
            else:
                y, p1, p2 = closed_loop_channels(rc, cfg, key)
            out.append({"y": y, "p1": p1, "p2": p2})
        return out

    def residual(self, values):
        parts = []
        for run, sim in zip(self.runs, self.simulate(values)):
            for ch in run.channels:
                parts.append((sim[ch] - jnp.asarray(getattr(run, ch))) / self.scales[ch])
        return jnp.concatenate(parts)

    def groups(self) -> list:
        g = []
        for i, run in enumerate(self.runs):
            for ch in run.channels:
                g += [f"run{i + 1}:{ch}"] * len(run.t)
        return g

    def params(self) -> list:
        return params_of(self.loaded, self.keys)

    @property
    def source(self) -> str:
        return f"Runs: {', '.join(r.path for r in self.runs)}; {self.mode} loop"


def params_of(loaded: LoadedCase, keys) -> list:
    """The keys as :class:`tuning.lsq.Param`: the case's values as the start, the bounds of LOG_SPAN."""
    rc = RigCase(loaded.case, loaded.rig.params)
    out = []
    for k in keys:
        v = value_of(rc, k)
        if k.log:
            if v <= 0:
                raise CaseError(f"--fit {k.name}: the case's value {v!r} is not > 0; a log-space fit needs a "
                                "positive start (set one in the case)")
            lo, hi = max(k.lo, v / LOG_SPAN), min(k.hi, v * LOG_SPAN)  # the case's parse keeps v <= k.hi
            out.append(lsq.Param(k.name, v, lo, hi, True))
        else:
            span = LOG_SPAN * k.scale
            out.append(lsq.Param(k.name, v, v - span, v + span, False, k.scale))
    return out


def problem(case: str, data: list, fit: str, *, open_loop: bool = False, raw: dict | None = None) -> Problem:
    """Read and check everything (case, keys, runs) before any simulation: bad input raises CaseError.
    ``raw``: the case's tables as the command line changed them (``--gains``, ``--set``), in place of
    the file ``case``."""
    loaded = load(case) if raw is None else parse(raw)
    if loaded.rig is None:
        raise CaseError(f"case {case!r}: calibrate needs a [rig] case (measured runs are sampled at rig.Ts)")
    keys = keys_of(fit, loaded)
    if not data:
        raise CaseError("--data: give at least one run file")
    cfg0 = loaded.rig.config
    u_max = float(loaded.rig.params.actuator.u_max)
    runs = [check_against(read_run(d), Ts=cfg0.Ts, u_max=u_max) for d in data]
    configs = []
    for r in runs:
        T = (len(r.t) - 1) * cfg0.Ts
        configs.append(dataclasses.replace(cfg0, T=T, window=(0.0, T)))
    s = loaded.rig.params.sensors
    scales = {"y": max(float(s.encoder_step) / math.sqrt(12.0), 1e-7),
              "p1": max(float(s.pressure_noise), 1e3), "p2": max(float(s.pressure_noise), 1e3)}
    return Problem(loaded, keys, runs, "open" if open_loop else "closed", scales, configs,
                   [[(c, len(r.t)) for c in r.channels] for r in runs])


def calibrate(prob: Problem, *, jacobian: str = "auto", max_evals: int = 30, secant_step: float = 1e-2,
              verbose=None) -> tuple:
    """Fit; returns (:class:`tuning.lsq.Fit`, the simulated channels at the optimum per run)."""
    params = prob.params()
    try:
        f = lsq.fit(prob.residual, params, prob.groups(), jacobian=jacobian, max_nfev=max_evals,
                    secant_step=secant_step, verbose=verbose)
    except ValueError as err:
        raise CaseError(f"calibrate: {err} (the start case does not simulate the runs)") from None
    sims = prob.simulate(jnp.asarray([f.values[k.name] for k in prob.keys]))
    return f, [{k: np.asarray(v) for k, v in s.items()} for s in sims]


# --- outputs --------------------------------------------------------------------------------------------


def calibrated_toml(prob: Problem, values: dict, case_path: str, out_dir: Path, stderr: dict, *,
                    reliable: bool = True, changed: dict | None = None) -> str:
    """A case file that includes the calibrated case and sets the fitted values (include-able itself).
    ``changed``: the tables the command line changed (``--gains``, ``--set``), written too, so that
    the file is the case that was fitted; a fitted key overrides them."""
    rc = RigCase(prob.loaded.case, prob.loaded.rig.params)
    tables: dict = {t: dict(kv) for t, kv in (changed or {}).items() if isinstance(kv, dict)}
    comments = {(t, k): "set on the command line (--gains/--set)" for t, kv in tables.items() for k in kv}
    fr = [float(x) for x in rc.core.plant.friction]
    offs = [float(rc.rig.sensors.pressure_offset1), float(rc.rig.sensors.pressure_offset2)]
    fitted: set = set()

    def put(t, key, v, text):  # a fitted entry; the first fitted part of it replaces a command-line comment
        tables.setdefault(t, {})[key] = v
        if (t, key) not in fitted:
            comments[(t, key)] = ""
            fitted.add((t, key))
        comments[(t, key)] += f" {text};"

    for k in prob.keys:
        v = values[k.name]
        se = stderr.get(k.name)
        note = f"fitted: ± {se:.3g} (1 s.e.)" if se is not None else "fitted: NOT identifiable from these runs (fit.json)"
        if not reliable:
            note += ", UNRELIABLE: the tangent check failed (fit.json)"
        if k.kind in ("plant", "mismatch", "gain"):
            put({"plant": "plant", "mismatch": "model_mismatch", "gain": "controller"}[k.kind], k.field, v, note)
        elif k.kind == "friction":
            fr[FRICTION_FIELDS.index(k.field)] = v
            put("plant", "friction", fr, f"γ{k.field[1]} {note}")
        elif k.kind == "rig" and k.field.startswith("pressure_offset"):
            offs[int(k.field[-1]) - 1] = v
            put("rig", "pressure_offset", offs, f"{k.field[-1]}: {note}")
        elif k.kind == "rig":
            put("rig", next(r for r, spec in RIG_KEYS.items() if spec[1] == k.field), v, note)
        else:
            put("initial", next(n for n, (f, _) in INITIAL.items() if f == k.field), v, note)
    rel = os.path.relpath(Path(case_path).resolve(), Path(out_dir).resolve())
    lines = ["# Written by `phajax calibrate` (tuning/calibrate.py): the fitted values over the case below.",
             f"# {prob.source}. SI units.",
             f"include = {rel!r}".replace("'", '"'), ""]
    for t, kv in tables.items():
        lines.append(f"[{t}]")
        for k, v in kv.items():
            lines.append(f"{k} = {toml_value(v)}   # {comments[(t, k)].strip().rstrip(';')}")
        lines.append("")
    return "\n".join(lines)


def fitted_values(f: lsq.Fit, params: list) -> dict:
    """The part of fit.json every calibration writes: keys, values, standard errors, start, bounds."""
    return {
        "keys": f.names,
        "values": f.values,
        "stderr": f.stderr,
        "stderr_fit_coordinate": f.stderr_x,
        "fit_coordinate": {q.name: ("ln" if q.log else f"value / {q.scale:g}") for q in params},
        "start": {q.name: q.start for q in params},
        "bounds": {q.name: [q.lo, q.hi] for q in params},
        "correlation": f.corr,
    }


def fit_json(prob: Problem, f: lsq.Fit, sims: list) -> dict:
    params = prob.params()
    per_run = []
    for i, (run, sim) in enumerate(zip(prob.runs, sims)):
        d = {"file": run.path, "samples": len(run.t), "T_s": float(run.t[-1])}
        for ch in run.channels:
            err = sim[ch] - getattr(run, ch)
            d[f"rms_{ch}"] = float(np.sqrt(np.mean(err ** 2)))
            d[f"noise_{ch}"] = f.sigma[f"run{i + 1}:{ch}"] * prob.scales[ch]
        per_run.append(d)
    return {
        "mode": f"{prob.mode} loop",
        **fitted_values(f, params),
        "residual_rms": per_run,
        "residual_rms_units": {"y": "m", "p1": "Pa", "p2": "Pa"},
        "channel_scales": prob.scales,
        "weighted_cost": f.cost,
        "covariance": {"form": "Newey-West sandwich per channel (tuning/lsq.py)", "correlation_length_rows": f.lags},
        "iterations": f.iterations,
        "residual_evaluations": f.nfev,
        "simulations": f.simulations,
        "jacobian": f.jacobian,
        "identifiability": f.identifiability,
        "success": f.success,
        "status": f.status,
        "message": f.message,
    }


def plots(prob: Problem, sims: list, out: Path) -> list:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from phajax.io import save_figure

    paths = []
    unit = {"y": (1e3, "y [mm]"), "p1": (1e-5, "p1 [bar]"), "p2": (1e-5, "p2 [bar]")}
    for i, (run, sim) in enumerate(zip(prob.runs, sims)):
        chs = run.channels
        fig, axes = plt.subplots(len(chs), 2, figsize=(11, 2.6 * len(chs)), squeeze=False)
        for j, ch in enumerate(chs):
            k, lab = unit[ch]
            m = getattr(run, ch)
            axes[j, 0].plot(run.t, m * k, lw=0.8, label="measured")
            axes[j, 0].plot(run.t, sim[ch] * k, lw=0.8, ls="--", label="simulated (fitted)")
            axes[j, 0].set(ylabel=lab)
            axes[j, 1].plot(run.t, (sim[ch] - m) * k, lw=0.6, color="C3")
            axes[j, 1].set(ylabel=f"residual {lab}")
        axes[0, 0].legend(fontsize=8)
        axes[0, 0].set_title(f"{Path(run.path).name}: measured and simulated")
        axes[0, 1].set_title("simulated − measured")
        for a in axes[-1]:
            a.set(xlabel="t [s]")
        fig.tight_layout()
        paths.append(save_figure(fig, out / f"run{i + 1}_fit.png"))
        plt.close(fig)
    return paths


def check_args(args):
    """The options both calibrations share (tuning.table_fit.run_cli checks them too)."""
    if args.max_evals is not None and args.max_evals < 1:
        raise CaseError(f"--max-evals = {args.max_evals!r}: must be a whole number > 0")
    if args.secant_step is not None and not (0 < args.secant_step < 1):
        raise CaseError(f"--secant-step = {args.secant_step!r}: must be in (0, 1) (a step in ln value)")


class _Bar:
    """The fit's progress on stderr: one step per Jacobian, out of the solver's budget (a fit that
    converges ends early); nothing with ``--quiet``."""

    def __init__(self, args, budget: int):
        from phajax.progress import Progress

        self.bar = None if getattr(args, "quiet", False) else Progress(budget, label="calibrate", unit="iterations")
        self.budget = budget

    def step(self, i: int, cost: float):
        if self.bar is not None:
            self.bar.update(min(i, self.budget), "" if cost != cost else f"cost {cost:.4g}")

    def close(self):
        if self.bar is not None:
            self.bar.close()


def progress_bar(args, budget: int) -> _Bar:
    return _Bar(args, budget)


def run_cli(args, raw: dict | None = None, changed: dict | None = None) -> int:
    """The body of ``phajax calibrate`` (phajax/cli.py registers the subcommand). ``raw``: the case as
    the command line changed it; ``changed``: just those changes (written into calibrated.toml)."""
    import json
    import time

    from phajax.io import write_json, write_text

    check_args(args)
    prob = problem(args.case, args.data or [], args.fit, open_loop=args.open_loop, raw=raw)
    t0 = time.perf_counter()
    bar = progress_bar(args, args.max_evals or 30)
    f, sims = calibrate(prob, jacobian=args.jacobian or "auto", max_evals=args.max_evals or 30,
                        secant_step=args.secant_step or 1e-2, verbose=bar.step)
    bar.close()
    wall = time.perf_counter() - t0
    out = Path(args.out)
    fj = fit_json(prob, f, sims)
    write_json(out / "fit.json", fj)
    write_text(out / "calibrated.toml", calibrated_toml(prob, f.values, args.case, out, f.stderr,
                                                        reliable=f.identifiability["tangent_check"]["smooth"],
                                                        changed=changed))
    plots(prob, sims, out)
    if getattr(args, "quiet", False):
        return 0
    bad = [k for k, v in f.identifiability["keys"].items() if not v["identifiable"]]
    for k in f.names:
        se = f.stderr[k]
        print(f"  {k} = {f.values[k]:.6g}" + (f" ± {se:.3g}" if se is not None else " (undetermined)")
              + ("" if k not in bad else f"   NOT IDENTIFIABLE: {f.identifiability['keys'][k]['why']}")
              + ("" if f.identifiability["keys"][k]["reliable"] else "   UNRELIABLE (tangent check)"))
    if "warning" in f.identifiability:
        print(f"  WARNING: {f.identifiability['warning']}")
    cond = f.identifiability["condition_number"]
    print(f"calibrate ({prob.mode} loop, {len(prob.runs)} run(s)): {f.iterations} iterations, {f.simulations} "
          f"simulations, condition number {'inf' if cond is None else f'{cond:.3g}'}; {f.message}; {wall:.1f} s -> {out}")
    if args.verbose:
        print(json.dumps(fj["residual_rms"], indent=2))
    return 0
