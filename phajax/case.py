"""Case files (TOML) → validated :class:`~phajax.simulate.Case` and :class:`~phajax.simulate.SimConfig`.

Every key is optional; a missing one takes the paper's value (section 5.1). SI units throughout.
Bad input raises :class:`CaseError` with one line naming the key, the value and what is allowed.

    [plant]           m, A, D, Km, V01, V02, beta_e, Ct, friction = [γ1, …, γ6]
    [model_mismatch]  b1, b2, b3                    (factors on the controller's b1, b2, b3)
    [reference]       kind = "arctan-sine" | "sine", amplitude [m], omega [rad/s]
    [disturbance]     kind = "paper" | "none"
    [controller]      kind = "spc" | "rnc" | "bdc", and that law's gains by the paper's names
    [constraint]      kb [m]
    [sim]             T, dt, sample_dt [s], window = [t0, t1] [s], observer = "derivative" | "printed"
    [initial]         y [m], v [m/s], dp [Pa]       (plant state at t = 0; default at rest at 0)
    [uncertainty]     distributions for Monte-Carlo runs (see :mod:`phajax.uncertainty`)
    [rig]             run on the virtual rig: sampling, sensors, actuator limits (:mod:`phajax.rig.case`)

A top-level ``include = "other.toml"`` (relative to the case file) reads that file first; the
case's own tables override it key by key (how the three rig cases share one calibrated rig).

A gains file (what ``phajax tune`` writes) holds a ``[controller]`` table; ``load(case, gains=…)``
puts it in place of the case's.

The paper's cases ship with the package (``phajax/cases/*.toml``, package data): :func:`case_file`
finds one by name through :mod:`importlib.resources`. Bad input raises :class:`~phajax.errors.CaseError`
(re-exported here), checked with the validators of :mod:`phajax.errors`.
"""

from __future__ import annotations

import json
import math
import re
import tomllib  # Python >= 3.11 (pyproject's requires-python)
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from . import controllers
from .conditions import COND38_RTOL
from .errors import MAX_SAMPLES, MAX_STEPS, check_size  # noqa: F401  (re-exported)
from .errors import CaseError, choice, items, known_keys, nonneg, number, positive, table  # CaseError re-exported
from .params import (
    Friction,
    Mismatch,
    ModelParams,
    PlantParams,
    no_disturbance,
    paper_disturbance,
    paper_mismatch,
    paper_plant,
)
from .plant import PlantState
from .references import KINDS as REFERENCE_KINDS
from .references import Reference, paper_reference
from .simulate import Case, SimConfig


@dataclass(frozen=True)
class LoadedCase:
    case: Case
    config: SimConfig
    controller: str
    raw: dict = field(default_factory=dict, compare=False)  # the validated input, for fingerprints
    rig: Any = None  # phajax.rig.case.RigSetup when the case has a [rig] section

    @property
    def uncertainty(self) -> dict:
        return dict(self.raw.get("uncertainty", {}))


SECTIONS = {
    "plant": {"m", "A", "D", "Km", "V01", "V02", "beta_e", "Ct", "friction"},
    "model_mismatch": {"b1", "b2", "b3"},
    "reference": {"kind", "amplitude", "omega"},
    "disturbance": {"kind"},
    "controller": None,  # depends on kind
    "constraint": {"kb"},
    "sim": {"T", "dt", "sample_dt", "window", "observer"},
    "initial": {"y", "v", "dp"},
    "uncertainty": None,  # validated by phajax.uncertainty against the built case
    "tuning": None,  # read and validated by the tuning package (phajax itself does not use it)
    "rig": None,  # validated by phajax.rig.case
}

DISTURBANCES = {"paper": paper_disturbance, "none": no_disturbance}


def default_window(T: float, window: tuple = SimConfig.window, *, start: float = 0.8) -> tuple:
    """The metric window of a run of horizon ``T`` [s] whose full-length window is ``window``:
    ``(min(t0, start·T), min(t1, T))``. The paper's (16, 20) s at T = 20 s, and the last 20 % of a
    shorter run (the rule a case with ``sim.T`` but no ``sim.window`` gets, and every script that
    shortens a run for a smoke test; the rig reproduction keeps the last half, ``start = 0.5``)."""
    return (min(window[0], start * T), min(window[1], T))


CASES_PACKAGE = "phajax"  # the shipped case files are package data: phajax/cases/*.toml


def case_file(name: str) -> Path:
    """A case file shipped with phajax, by name (``"paper_sim"`` or ``"paper_sim.toml"``), found through
    :mod:`importlib.resources` (the one copy of the paper's cases; ``include`` resolves beside it)."""
    fname = name if name.endswith(".toml") else f"{name}.toml"
    path = resources.files(CASES_PACKAGE).joinpath("cases", fname)
    if not path.is_file():
        raise CaseError(f"built-in case {name!r}: not found; shipped: {', '.join(builtin_cases())}")
    return Path(str(path))


def builtin_cases() -> list:
    """The names of the shipped case files."""
    d = resources.files(CASES_PACKAGE).joinpath("cases")
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def _section(raw: dict, name: str) -> dict:
    sec = table(name, raw.get(name, {}))
    if SECTIONS[name] is not None:
        known_keys(name, sec, SECTIONS[name])
    return sec


def _a(x: float):
    return jnp.asarray(x, dtype=float)


def parse(raw: dict, *, check_step: bool = True) -> LoadedCase:
    """Validate a case given as a dict (the parsed TOML) and build the pytrees.

    ``check_step=False`` skips the RK4 stability guard (phajax/stability.py), for a study that
    runs outside the bound on purpose (experiments/convergence_study.py's 1 ms row)."""
    for k in raw:
        if k not in SECTIONS:
            raise CaseError(f"[{k}]: unknown section; allowed: {', '.join(SECTIONS)}")
        table(k, raw[k])  # `tuning = 3` is not a table, whichever layer reads it

    # --- plant -----------------------------------------------------------------------------
    sp = _section(raw, "plant")
    base = paper_plant()
    vals = {}
    # Ct > 0 too: the laws divide by b3 = Ct·(1/V1 + 1/V2), and a real pump and cylinder leak
    for key in ("m", "A", "D", "Km", "V01", "V02", "beta_e", "Ct"):
        vals[key] = positive(f"plant.{key}", sp.get(key, float(getattr(base, key))))
    fr = sp.get("friction", [float(x) for x in base.friction])
    items("plant.friction", fr, 6, "a list of 6 numbers [γ1, …, γ6]")
    fr = [nonneg(f"plant.friction[{i + 1}]", x) for i, x in enumerate(fr)]

    sd = _section(raw, "disturbance")
    dist = DISTURBANCES[choice("disturbance.kind", sd.get("kind", "paper"), list(DISTURBANCES))]()

    plant = PlantParams(**{k: _a(v) for k, v in vals.items()}, friction=Friction(*map(_a, fr)),
                        disturbance=dist)

    sm = _section(raw, "model_mismatch")
    mm0 = paper_mismatch()
    mm = Mismatch(*(_a(positive(f"model_mismatch.{k}", sm.get(k, float(getattr(mm0, k)))))
                    for k in ("b1", "b2", "b3")))

    # --- reference and constraint ----------------------------------------------------------
    sr = _section(raw, "reference")
    r0 = paper_reference()
    kind = choice("reference.kind", sr.get("kind", r0.kind), sorted(REFERENCE_KINDS))
    amp = nonneg("reference.amplitude", sr.get("amplitude", float(r0.amplitude)))
    omega = positive("reference.omega", sr.get("omega", float(r0.omega)))
    reference = Reference(_a(amp), _a(omega), kind)

    sc = _section(raw, "constraint")
    kb = positive("constraint.kb", sc.get("kb", 1.2e-3))

    si = _section(raw, "initial")
    y0 = number("initial.y", si.get("y", 0.0))
    v0 = number("initial.v", si.get("v", 0.0))
    p0 = number("initial.dp", si.get("dp", 0.0))
    e1_0 = y0 - float(reference(_a(0.0)).yd)
    if abs(e1_0) >= kb:
        raise CaseError(f"initial.y = {y0!r}: the initial error |e1(0)| = {abs(e1_0):.6g} m must be < constraint.kb = {kb!r}")

    # the chamber volumes must stay positive over the stroke the loop can reach, |y| <= max|y_d| + kb
    stroke = amp * (1.0 if kind == "sine" else (math.pi / 4) / 0.7854) + kb
    stroke = max(stroke, abs(y0))
    for v in ("V01", "V02"):  # kb alone can exceed the chamber: blame it, not the volume
        if vals["A"] * kb >= vals[v]:
            raise CaseError(f"constraint.kb = {kb!r}: the stroke |y| <= amplitude + kb it allows would empty "
                            f"chamber {v[2]} (needs kb < plant.{v}/plant.A = {vals[v] / vals['A']:.6g} m)")
    if vals["V01"] - vals["A"] * stroke <= 0:
        raise CaseError(f"plant.V01 = {vals['V01']!r}: V01 − A·y must stay > 0 for |y| <= {stroke:.6g} m (needs V01 > {vals['A'] * stroke:.6g})")
    if vals["V02"] - vals["A"] * stroke <= 0:
        raise CaseError(f"plant.V02 = {vals['V02']!r}: V02 − A·y must stay > 0 for |y| <= {stroke:.6g} m (needs V02 > {vals['A'] * stroke:.6g})")

    # --- controller --------------------------------------------------------------------------
    sctl = table("controller", raw.get("controller", {}))
    name = choice("controller.kind", sctl.get("kind", "spc"), list(controllers.REGISTRY))
    ctl = controllers.get(name)
    fields = ctl.gains_type._fields
    for k in sctl:
        if k != "kind" and k not in fields:
            raise CaseError(f"controller.{k}: not a gain of {name}; allowed: {', '.join(fields)}")
    preset = ctl.preset()
    gains = ctl.gains_type(*(_a(positive(f"controller.{k}", sctl.get(k, float(getattr(preset, k)))))
                             for k in fields))
    if name == "spc":
        rmax = float(gains.r) * (kb - abs(e1_0))
        if float(gains.rho) > rmax * (1.0 + COND38_RTOL):
            raise CaseError(f"controller.rho = {float(gains.rho)!r}: condition (38) needs rho <= r·(kb − |e1(0)|) = {rmax:.6g}")

    # --- sim ----------------------------------------------------------------------------------
    ss = _section(raw, "sim")
    d = SimConfig()
    T = positive("sim.T", ss.get("T", d.T))
    dt = positive("sim.dt", ss.get("dt", d.dt))
    sample_dt = positive("sim.sample_dt", ss.get("sample_dt", d.sample_dt))
    window = ss.get("window", list(default_window(T, d.window)) if "T" in ss else list(d.window))
    items("sim.window", window, 2, "[t0, t1] in seconds")
    window = (nonneg("sim.window[0]", window[0]), positive("sim.window[1]", window[1]))
    observer = ss.get("observer", d.observer)
    if window[1] > T * (1 + 1e-12) and window[0] < window[1]:
        raise CaseError(f"sim.window = {list(window)!r}: ends after sim.T = {T!r}; give a window inside [0, T] "
                        f"(e.g. sim.window = [{default_window(T)[0]:g}, {default_window(T)[1]:g}], what a case without "
                        f"sim.window gets)")
    check_size(T, dt, sample_dt)
    try:
        config = SimConfig(T=T, dt=dt, sample_dt=sample_dt, window=window, observer=observer)
    except ValueError as err:
        raise CaseError(str(err)) from None
    i0, i1 = config.window_samples
    if i1 <= i0:
        raise CaseError(f"sim.window = {list(window)!r}: holds no sample (samples every sim.sample_dt = "
                        f"{sample_dt:g} s, those with t0 < t <= t1 count); widen it")

    model = ModelParams(nominal=plant, mismatch=mm)
    x0 = PlantState(_a(y0), _a(v0), _a(p0))
    rig = None
    if "rig" in raw:
        from .rig.case import parse as parse_rig

        rig = parse_rig(raw["rig"], T=T, window=window, kb=kb, observer=observer)
    loaded = LoadedCase(Case(plant, model, reference, gains, _a(kb), x0), config, name, raw, rig)
    if "uncertainty" in raw:
        from . import uncertainty

        uncertainty.parse(table("uncertainty", raw["uncertainty"]), loaded.case)  # validate now, not when a run starts
    if check_step:
        _check_step(loaded)
    return loaded


def _check_step(loaded: LoadedCase):
    """Refuse a step at which RK4 is unstable for the case's stiffest mode (phajax.stability), over
    the worst plant its [uncertainty] can draw: rig.dt on the rig, sim.dt in the core."""
    from . import stability
    from .simulate import prepare

    c = loaded.case
    fr, m, moved = stability.worst_plant(c.plant.friction, c.plant.m, loaded.raw.get("uncertainty"))
    what = "the worst plant of [uncertainty]" if moved else "the case's plant"
    try:
        if loaded.rig is not None:
            rp, rc = loaded.rig.params, loaded.rig.config
            h = rp.hydraulics
            modes = stability.rig_modes(
                fr, m, motor_tau=rp.actuator.motor_tau if rc.motor_dynamics else None,
                beta_e=c.plant.beta_e, V0=min(float(c.plant.V01), float(c.plant.V02)),
                charge_conductance=h.charge_conductance if rc.plant == "full" else 0.0,
                relief_conductance=h.relief_conductance if rc.plant == "full" else 0.0)
            stability.check_rig(rc.dt, modes, what)
        else:
            prep = prepare(c)
            law = controllers.get(loaded.controller)  # a law's own states decay at decay(gains) (BDC: 1/τ1, 1/τ2)
            rates = tuple(float(r) for r in jax.tree.leaves(law.decay(c.gains))) if law.decay is not None else ()
            stability.check_core(loaded.config.dt, stability.core_modes(fr, m, prep.l1, prep.l2, rates), what)
    except ValueError as err:
        raise CaseError(str(err)) from None


MAX_FILE_BYTES = 1 << 20  # a case or gains file is a few kB; anything past 1 MiB is not one


def read_toml(path: str | Path, what: str = "case file") -> dict:
    """A TOML file's tables; a missing, unreadable, oversized, non-UTF-8 or malformed file is a
    :class:`CaseError` naming the file (a directory included)."""
    path = Path(path)
    try:
        if path.is_dir():
            raise CaseError(f"{what} {str(path)!r}: is a directory; give a TOML file")
        with open(path, "rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except FileNotFoundError:
        raise CaseError(f"{what} {str(path)!r}: not found") from None
    except OSError as err:
        raise CaseError(f"{what} {str(path)!r}: cannot be read ({err.strerror or err})") from None
    if len(data) > MAX_FILE_BYTES:
        raise CaseError(f"{what} {str(path)!r}: larger than {MAX_FILE_BYTES >> 20} MiB; not a case file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise CaseError(f"{what} {str(path)!r}: not UTF-8 text (byte {err.start}); TOML files are UTF-8") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CaseError(f"{what} {str(path)!r}: not valid TOML ({err})") from None
    except (RecursionError, ValueError, OverflowError) as err:  # deeply nested arrays, odd numbers
        raise CaseError(f"{what} {str(path)!r}: not readable TOML ({type(err).__name__})") from None


def parse_value(key: str, text: str):
    """The value of ``--set KEY=VALUE`` as TOML reads it (``2``, ``1e-4``, ``[0.1, 0.2]``, ``"rnc"``,
    ``{ dist = "uniform", low = 6, high = 9 }``); a bare word (``rnc``) is taken as the string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError, ValueError, OverflowError):
        if re.fullmatch(r"[A-Za-z_][A-Za-z0-9_-]*", text):
            return text
        raise CaseError(f"--set {key}={text}: the value is not a TOML value (a number, true/false, "
                        f"a quoted string, [a, list] or {{ a = table }})") from None


def override(raw: dict, assignments) -> dict:
    """``raw`` with each ``KEY=VALUE`` of ``assignments`` (``--set sim.T=2``) put in place: dotted keys
    name nested tables, created where missing. The result is validated by :func:`parse` exactly like
    a file (an unknown key is refused there, by name)."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    for a in assignments or ():
        key, eq, text = a.partition("=")
        key = key.strip()
        parts = key.split(".")
        if not eq or not key or not all(re.fullmatch(r"[A-Za-z0-9_-]+", p) for p in parts):
            raise CaseError(f"--set {a!r}: must be KEY=VALUE with a dotted key, e.g. --set sim.T=2")
        value = parse_value(key, text.strip())
        node = out
        for i, p in enumerate(parts[:-1]):
            nxt = node.get(p, {})
            if not isinstance(nxt, dict):
                raise CaseError(f"--set {key}: {'.'.join(parts[: i + 1])} = {nxt!r} is not a table")
            node[p] = nxt = dict(nxt)
            node = nxt
        node[parts[-1]] = value
    return out


def with_gains(raw: dict, gains_raw: dict) -> dict:
    """The case ``raw`` with its [controller] table replaced by the gains file's."""
    ctl = gains_raw.get("controller")
    if not isinstance(ctl, dict) or "kind" not in ctl:
        raise CaseError("gains file: needs a [controller] table with kind and the gains")
    extra = set(gains_raw) - {"controller"}
    if extra:
        raise CaseError(f"gains file: unknown section [{sorted(extra)[0]}]; a gains file holds [controller] only")
    return {**raw, "controller": dict(ctl)}


def _with_include(raw: dict, path: Path, depth: int = 0) -> dict:
    inc = raw.get("include")
    if inc is None:
        return raw
    if not isinstance(inc, str):
        raise CaseError(f"include = {inc!r}: must be a file name (a string)")
    if depth > 4:
        raise CaseError(f"include = {inc!r}: includes nested more than 4 deep")
    base_path = (path.parent / inc)
    base = _with_include(read_toml(base_path, "included file"), base_path, depth + 1)
    merged = {k: (dict(v) if isinstance(v, dict) else v) for k, v in base.items()}
    for k, v in raw.items():
        if k == "include":
            continue
        if isinstance(v, dict) and isinstance(merged.get(k), dict):
            merged[k] = {**merged[k], **v}
        else:
            merged[k] = v
    merged.pop("include", None)
    return merged


def read_case(path: str | Path) -> dict:
    """A case file's tables, with its ``include`` (if any) merged in."""
    return _with_include(read_toml(path), Path(path))


def load(path: str | Path, gains: str | Path | None = None, *, check_step: bool = True) -> LoadedCase:
    """Read and validate a TOML case file, with the gains of a gains file if given.

    ``check_step=False`` skips the integrator's stability guard (for analyses that do not simulate).
    """
    raw = _with_include(read_toml(path), Path(path))
    if gains is not None:
        raw = with_gains(raw, read_toml(gains, "gains file"))
    return parse(raw, check_step=check_step)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"to_toml: {type(v).__name__} is not a TOML value")


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k, ensure_ascii=False)


def to_toml(raw: dict) -> str:
    """A case's tables as TOML text (top-level values first, then one ``[table]`` each; deeper tables
    inline). ``tomllib.loads(to_toml(raw)) == raw`` for any dict TOML can hold."""
    top = [f"{_toml_key(k)} = {toml_value(v)}" for k, v in raw.items() if not isinstance(v, dict)]
    lines = top + ([""] if top else [])
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append(f"[{_toml_key(k)}]")
            lines += [f"{_toml_key(kk)} = {toml_value(vv)}" for kk, vv in v.items()]
            lines.append("")
    return "\n".join(lines)


def gains_toml(controller: str, gains) -> str:
    """A gains file for ``gains`` (loadable by simulate, montecarlo and tune)."""
    lines = ["[controller]", f'kind = "{controller}"']
    lines += [f"{k} = {float(v)!r}" for k, v in zip(gains._fields, gains)]
    return "\n".join(lines) + "\n"


def paper_case(controller: str = "spc", check_step: bool = True, **sim) -> LoadedCase:
    """The paper's simulation case (section 5.1) for one controller; ``sim`` overrides [sim] keys."""
    return parse({"controller": {"kind": controller}, "sim": dict(sim)}, check_step=check_step)
