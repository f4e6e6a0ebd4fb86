"""Scenario tuning by one CMA-ES run with cutting planes (``[tuning] strategy = "population"``).

The problem is the rounds' (:mod:`tuning.scenario`): minimise F over the training plants S0 subject to
every constraint h ≤ 0 on the scenario set S ⊇ S0, in the run's box around the start. Only the
solver changes: one CMA-ES run (the ``cma`` package) over the whole budget, whose distribution is kept
while S grows, in place of rounds of phase I and SLSQP that start afresh on each new S.

Why (docs/scenario_tuning.md, "Against CMA-ES on the tuner's own problem" and "CMA-ES with cutting
planes"): on the tuner's final scenario set CMA-ES reached the rounds' F with fewer simulations, a
CMA-ES restarted every round lost what it had learned, and one run with cuts between generations
(``experiments/cma_cutting_planes.py``) gave a far tighter held-out tail than the rounds at about the
same simulation count. That experiment also showed its weak point: on seed 2029 its incumbent was
dropped by a cut late in the run and it returned nothing. Here an **archive** fixes that.

Per generation: ``popsize`` members in one vmapped call on S (cost only; the cliff costs a
population nothing), told to CMA-ES as ranks (feasible members by F ahead of every infeasible one by
its violation V, :func:`tuning.scenario.violation`); the feasible ones enter the archive, the
``archive`` best kept. The incumbent is the archive's best. Every ``every`` generations, if the pool
has not seen the incumbent, the cut (:func:`tuning.scenario.cut`): the ``add`` most violating pool
plants join S and every archive member is run on them (on them only: F is over S0, which does not
change) and leaves the archive if it breaches there. When the pool is clean at the incumbent and F
has not improved by 0.01 for ``patience`` generations, the round check (the incumbent on S at a
quarter step; if it fails, the search goes on at that step, at most ``refine`` times) and, where the
search's horizon is shorter than the case's, the late check (the pool at the case's horizon; plants
failing there join S and the horizon doubles); after either, the archive is judged again on the
whole S and the search goes on. It stops when both pass, or when ``budget`` simulation-equivalents
are spent; then the pool sees the incumbent and, while it is not clean, the next archive member (at
most :data:`FINAL_TRIES` passes). The checks after it are the rounds' (:func:`tuning.scenario.close_run`).

``--resume``: the state is written after every generation (JSON, as the rounds'), CMA-ES's
distribution and its random stream beside it (``<checkpoint>.cma.pkl``); a resumed run ends with the
same numbers as an uninterrupted one.
"""

from __future__ import annotations

import math
import pickle
import time
from pathlib import Path

import numpy as np

from . import scenario as sc
from .parameterisation import Parameterisation

FINAL_TRIES = 4  # pool passes at the end, down the archive, for a returned point the pool is clean at
GAIN = 0.01  # an improvement of F by more than this restarts the patience


def cma_file(checkpoint: Path) -> Path:
    """Where CMA-ES's distribution and random stream are kept beside the JSON checkpoint."""
    return Path(str(checkpoint) + ".cma.pkl")


def _save(st: sc.State, es, rng, checkpoint: Path | None, meta: dict):
    if checkpoint is None:
        return
    tmp = Path(str(cma_file(checkpoint)) + ".tmp")
    tmp.write_bytes(pickle.dumps({"es": es, "rng": rng}))
    tmp.replace(cma_file(checkpoint))
    st.save(checkpoint, meta)  # last: a JSON state always has its distribution beside it


def _screen(ev: sc.Evaluator, thetas: np.ndarray, plants: dict, settings: sc.Settings, counter: sc.Counter):
    """V of each θ on ``plants`` (cost only), the θ padded to ``archive`` rows so the pass compiles once."""
    k = len(thetas)
    rows = np.r_[np.arange(k), np.zeros(max(settings.archive - k, 0), int)]
    v = ev.values_many(thetas[rows], plants)
    counter.value_plants += sc._n(plants) * len(rows) * counter.weight
    counter.value_calls += 1
    return sc.violation(v["h"].reshape(len(rows), -1), settings.slack)[:k], v


def rank_key(f: float, hmax: float, cutoff: float | None) -> tuple:
    """A feasible member's place: by F; with a resolution floor (``cutoff`` = ln(2·floor), F of typical
    errors at the sensor's resolution), F below the cutoff counts as the cutoff and ties rank by the
    largest constraint value, most margin first. Below the resolution there is nothing to win, and the
    freedom left goes to robustness instead of into the corner where the error is made of bursts
    (docs/scenario_tuning.md, "One CMA-ES run with cutting planes as a strategy")."""
    return (max(f, cutoff), hmax) if cutoff is not None else (f, 0.0)


def _keep(archive: list, thetas, fs, hs, size: int, cutoff: float | None) -> list:
    """The archive with the new feasible members [θ, F, max h], best first (:func:`rank_key`), ``size``
    at most (stable order)."""
    merged = archive + [[np.asarray(t, float).tolist(), float(f), float(h)] for t, f, h in zip(thetas, fs, hs)]
    return sorted(merged, key=lambda e: rank_key(e[1], e[2], cutoff))[:size]


def ranks(v, f, hmax, cutoff: float | None) -> np.ndarray:
    """CMA-ES's values for a generation: feasible members by :func:`rank_key` (0, 1, …) ahead of every
    infeasible one (1e3 + its violation)."""
    out = 1e3 + np.asarray(v, float)
    ok = np.flatnonzero(np.asarray(v) == 0)
    order = sorted(ok, key=lambda i: rank_key(float(f[i]), float(hmax[i]), cutoff))
    out[np.asarray(order, int)] = np.arange(len(order), dtype=float)
    return out


def cutoff_of(ev: sc.Evaluator, settings: sc.Settings) -> float | None:
    """ln(2·floor) of the resolution floor in F's units (mm²·s over the run's window), None without one."""
    return math.log(2.0 * ev.floor) if settings.resolution > 0 and ev.floor > 0 else None


def _hmax(vals: dict, n: int) -> np.ndarray:
    """Each of the first ``n`` members' largest constraint value over the plants of a :func:`_screen`."""
    return vals["h"][:n].reshape(n, -1).max(axis=1)


def rejudge(ev: sc.Evaluator, archive: list, plants: dict, settings: sc.Settings, counter: sc.Counter,
            n_obj: int) -> list:
    """Every archive member on the whole S (after the step or the horizon changed): their new F, and
    only those still feasible."""
    if not archive:
        return []
    th = np.array([e[0] for e in archive])
    v, vals = _screen(ev, th, plants, settings, counter)
    f = np.array([sc.measure_value(row[:n_obj], settings) for row in vals["logise"][: len(th)]])
    hm = _hmax(vals, len(th))
    return _keep([], th[v == 0], f[v == 0], hm[v == 0], settings.archive, cutoff_of(ev, settings))


def tune(case, param: Parameterisation, config, spec, theta0, *, settings: sc.Settings = sc.Settings(),
         checkpoint: Path | None = None, resume: bool = False, meta: dict | None = None, progress=None,
         log=print) -> sc.Result:
    """One CMA-ES run with cutting planes from θ0 (the module's docstring), then the rounds' checks."""
    import cma  # noqa: PLC0415

    say = log or (lambda *_: None)
    meta = meta or {}
    s = settings
    r = sc.open_run(case, param, config, spec, theta0, s, checkpoint, resume, meta, say)
    st, pool, counter = r.state, r.pool, r.state.counter
    if st.gen and checkpoint is not None:
        saved = pickle.loads(cma_file(checkpoint).read_bytes())
        es, rng = saved["es"], saved["rng"]
    else:
        np.random.seed(s.search_seed)  # pycma draws from numpy's global stream: it is kept apart below
        es = cma.CMAEvolutionStrategy(r.theta0, s.sigma, {
            "bounds": [list(r.lower), list(r.upper)], "popsize": s.popsize, "seed": s.search_seed, "verbose": -9,
            "tolfun": 0, "tolx": 0, "tolstagnation": 10**9})
        rng = np.random.get_state()
    in_set = np.zeros(s.pool, bool)
    in_set[st.added] = True
    last_pool = None

    def plants():
        return sc._scenarios(r.base, pool, st)

    def problem():
        return sc.SetProblem(r.ev, plants(), s, counter, n_obj=r.n_set)

    def pool_check(theta) -> bool:
        """The cut at θ: its picks join S, the archive is screened on them. True if the pool is clean."""
        nonlocal last_pool
        pm, hmax, pick = sc.cut(r.ev, theta, pool, in_set, s, counter)
        last_pool = (np.asarray(theta, float).copy(), pm)
        clean = bool(hmax.max() <= 0)
        dropped = 0
        if pick:
            in_set[pick] = True
            st.added = st.added + pick
            if st.archive:
                th = np.array([e[0] for e in st.archive])
                v, vals = _screen(r.ev, th, sc._take(pool, np.asarray(pick)), s, counter)
                hm = _hmax(vals, len(th))
                dropped = int(np.sum(v > 0))
                if dropped == len(v):  # every member breaches a new plant: the least violating is what there is
                    st.least = [st.archive[int(np.argmin(v))][0], float(v.min())]
                kept = [[e[0], e[1], max(e[2], float(h))] for e, h, ok in zip(st.archive, hm, v == 0) if ok]
                st.archive = _keep(kept, [], [], [], s.archive, cutoff_of(r.ev, s))
        st.checked, st.clean = np.asarray(theta, float).tolist(), clean
        prob = problem()
        row = {"round": len(st.rounds), "generation": st.gen, "set_size": prob.n,
               "set_f": st.archive[0][1] if st.archive else float("nan"),
               "set_hmax": prob.hmax(np.asarray(theta, float)),
               "pool_violating": int(np.sum(hmax > 0)), "pool_breached": int(pm["breached"].sum()),
               "pool_left_kb": int(pm["violated"].sum()), "pool_hmax": float(hmax.max()),
               "pool_hmax_by": dict(zip(r.ev.constraint_names, pm["h"].max(axis=0).tolist())),
               "pool_median_ise_mm2s": float(np.median(pm["ise"][pm["finite"]])) * 1e6 if pm["finite"].any()
               else float("nan"), "added": pick, "archive_dropped": dropped, "archive": len(st.archive),
               "dt": st.dt, "T": sc.horizon_of(r.train), "gains": sc.gains_dict(param, np.asarray(theta), r.ev),
               "sim_equivalents": counter.sim_equivalents(), "wall_s": time.time() - r.t_start}
        st.rounds.append(row)
        say(f"[tune] generation {st.gen}: pool check at F {row['set_f']:.4g}: {row['pool_violating']} violating, "
            f"{len(pick)} joined S (|S| = {prob.n}), {dropped} left the archive, {row['sim_equivalents']:.0f} sim-eq")
        return clean

    def retrain(new_train, dt):
        """The search at another horizon or step: a new evaluator, the archive judged again on S."""
        r.train = new_train
        r.run_cfg = new_train if dt == sc.step_of(config) else sc.at_step(new_train, dt)
        r.ev = sc.evaluator(case, param, r.run_cfg, s, stiffness_dt=sc.step_of(config))
        st.archive = rejudge(r.ev, st.archive, plants(), s, counter, r.n_set)
        st.checked, st.clean, st.last_gain = None, False, st.gen

    if st.gen == 0 and not st.gens:  # the start itself: if it is feasible, it is the first incumbent
        v, f, h0 = problem().many(r.theta0[None])  # (V, F, max h)
        if v[0] == 0:
            st.archive = _keep([], r.theta0[None], f, h0, s.archive, cutoff_of(r.ev, s))
        else:
            st.least = [r.theta0.tolist(), float(v[0])]

    def search():
        """Generations until the incumbent converges or the budget is spent (``st.stopped`` says which)."""
        nonlocal rng
        limit = s.budget * (1 + len(st.refinements))  # each refinement of the step: a fresh budget at that step
        while not st.stopped and counter.sim_equivalents() < limit:
            prob = problem()
            np.random.set_state(rng)
            pop = np.asarray(es.ask())
            v, f, hmax = prob.many(pop)
            cut_f = cutoff_of(r.ev, s)
            es.tell(list(pop), ranks(v, f, hmax, cut_f).tolist())
            rng = np.random.get_state()
            st.gen += 1
            ok = v == 0
            before = rank_key(*st.archive[0][1:], cut_f) if st.archive else (math.inf, math.inf)
            if ok.any():
                st.archive = _keep(st.archive, pop[ok], f[ok], hmax[ok], s.archive, cut_f)
                now = rank_key(*st.archive[0][1:], cut_f)
                if now[0] < before[0] - GAIN or (now[0] == before[0] and now[1] < before[1] - GAIN):
                    st.last_gain = st.gen
            elif st.least is None or v.min() < st.least[1]:
                st.least = [pop[int(np.argmin(v))].tolist(), float(v.min())]
            inc = st.archive[0][0] if st.archive else None
            if pool is not None and inc is not None and st.gen % s.every == 0 and st.checked != inc:
                pool_check(inc)
                inc = st.archive[0][0] if st.archive else None
            st.gens.append({"generation": st.gen, "sim_equivalents": counter.sim_equivalents(),
                            "wall_s": time.time() - r.t_start, "best_f": st.archive[0][1] if st.archive else None,
                            "feasible": int(ok.sum()), "set_size": prob.n, "sigma": float(es.sigma), "dt": st.dt})
            if progress:
                progress(min(99, int(100 * counter.sim_equivalents() / limit)), 100,
                         f"F {st.archive[0][1]:.4g}" if st.archive else "no feasible member yet")
            if (inc is not None and (pool is None or (st.checked == inc and st.clean))
                    and st.gen - st.last_gain >= s.patience and accepted(np.asarray(inc))):
                st.stopped = "converged"
            _save(st, es, rng, checkpoint, meta)
        st.stopped = st.stopped or "budget"

    def accepted(th) -> bool:
        """The round check and the late check at a converged incumbent; False if either changed the search."""
        if len(st.refinements) < s.refine:  # the step follows the candidate (tuning.scenario.round_check)
            rc = sc.round_check(case, param, r.run_cfg, s, th, plants())
            counter.value_plants += 4 * sc._n(plants()) * counter.weight
            if not rc["passed"]:
                refine({"kind": "round_check", **rc})
                return False
        if pool is not None and sc.horizon_of(r.train) < sc.horizon_of(config):
            ev_case = sc.evaluator(case, param, sc.at_step(config, st.dt), s, stiffness_dt=sc.step_of(config))
            n_late, late_pick, late_h = sc.late_check(ev_case, th, pool, in_set, s, counter)
            if n_late:  # they join S, and the search runs twice as long from now on
                in_set[late_pick] = True
                retrain(sc.lengthen(st, config, s, r.train, (n_late, late_pick, late_h),
                                    {"round": len(st.rounds), "generation": st.gen}, say, f"generation {st.gen}",
                                    "the search runs"), st.dt)
                return False
        return True

    def refine(check: dict):
        """The search goes on at a quarter of its step (the incumbent's numbers were the integrator's)."""
        st.refinements.append({"round": len(st.rounds), "generation": st.gen, **check})
        st.dt = st.dt / 4  # (both checks' dt_fine)
        counter.weight *= 4
        say(f"[tune] generation {st.gen}: the incumbent fails the {check['kind'].replace('_', ' ')} at dt = "
            f"{check['dt']:g} s; the search goes on at {st.dt:g} s with a fresh budget")
        retrain(r.train, st.dt)

    def certify() -> int:
        """The returned point: one the pool is clean at, down the archive (at most FINAL_TRIES passes)."""
        tries = 0
        while (pool is not None and st.archive and not (st.checked == st.archive[0][0] and st.clean)
               and tries < FINAL_TRIES):
            if st.checked == st.archive[0][0] and not st.rounds[-1]["added"]:
                break  # the pool's violators at this point are in S already (a plant the batch's chaos moves
                # across its margin): another pass would see the same
            pool_check(st.archive[0][0])
            tries += 1
        return tries

    first_check = None
    while True:
        search()
        tries = certify()
        if not st.archive or len(st.refinements) >= s.refine:
            break
        # the quarter-step check that close_run ends with, at the incumbent: if it fails, the search goes on
        # a quarter step finer ("re-run at the finer step"), not the check at a looser tolerance
        th = np.asarray(st.archive[0][0])
        chk = sc.counted_step_check(case, param, config, sc.at_step(config, st.dt), s, th,
                                    sc.check_set(r.ev, th, r.base, pool, st, s, last_pool), counter)
        if chk["passed"]:
            first_check = chk
            break
        st.stopped = ""
        refine({"kind": "step_check", **chk})
        _save(st, es, rng, checkpoint, meta)
    stop = st.stopped
    if st.archive:
        st.theta = st.archive[0][0]
        st.done = pool is None or (st.checked == st.theta and st.clean)
    else:  # never feasible on S: the least violating member, and the checks say what it is worth
        st.theta = (st.least or [r.theta0.tolist()])[0]
        st.done = False
        say("[tune] no member was feasible on the scenario set within the budget; returning the least violating")
    st.log.append({"strategy": "population", "stop": stop, "generations": st.gen, "final_pool_checks": tries,
                   "archive": len(st.archive), "f": st.archive[0][1] if st.archive else None,
                   "sigma": float(es.sigma), "wall_s": time.time() - r.t_start})
    say(f"[tune] {stop} after {st.gen} generations, {counter.sim_equivalents():.0f} sim-eq, |S| = "
        f"{sc._n(plants())}, F {st.log[-1]['f']}")
    return sc.close_run(case, param, config, spec, s, r, last_pool, progress, 99, 100, say, first_check)
