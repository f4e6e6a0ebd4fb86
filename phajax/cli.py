"""The ``phajax`` command: thin wrappers over the library and the experiments.

Exit status 0 on success, 2 on bad input (one line on stderr naming the key), with nothing written.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from .case import CaseError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, as for a bad case
        self.exit(2, f"{self.prog}: error: {message}\n")


def _cmd_simulate(args) -> int:
    import jax

    from . import case as case_mod
    from .io import write_json, write_npz
    from .metrics import report, trajectory_arrays
    from .simulate import simulate

    loaded = case_mod.load(args.case)
    t0 = time.perf_counter()
    res = jax.block_until_ready(simulate(loaded.case, loaded.config))
    wall = time.perf_counter() - t0
    rep = report(res.metrics)
    out = Path(args.out)
    write_npz(out / "trajectory.npz", trajectory_arrays(res.trajectory))
    write_json(out / "metrics.json", rep)
    flag = "VIOLATED" if rep["violated"] else "within kb"
    print(f"{loaded.controller}: MAX {rep['max_mm']:.4f} mm, ISE {rep['ise_mm2s']:.4g} mm^2*s, "
          f"ITAE {rep['itae']:.4g} mm*s^2 over {list(loaded.config.window)} s; {flag}; "
          f"{wall:.1f} s (compile included) -> {out}")
    return 0


def _cmd_reproduce(args) -> int:
    if args.what == "paper-sim":
        from experiments import paper_simulation

        if args.T is not None and args.T <= 0:
            raise CaseError(f"--T = {args.T!r}: must be > 0")
        paper_simulation.main(Path(args.out), T=args.T if args.T is not None else 20.0)
        return 0
    raise CaseError(f"reproduce {args.what!r}: unknown; allowed: paper-sim")


def _cmd_conditions(args) -> int:
    import json

    from . import case as case_mod
    from .conditions import condition_38, lemma1_bounds, rho_max, theorem1
    from .params import model_coefficients

    loaded = case_mod.load(args.case)
    c = loaded.case
    if loaded.controller != "spc":
        raise CaseError(f"controller.kind = {loaded.controller!r}: the paper's conditions concern 'spc'")
    e1_0 = float(c.x0.x1 - c.reference(c.x0.x1 * 0).yd)
    th = theorem1(c.gains, model_coefficients(c.model, c.x0.x1 * 0))
    lb = lemma1_bounds(c.gains, c.kb, e1_0)
    print(json.dumps({
        "condition_38": {"holds": bool(condition_38(c.gains, c.kb, e1_0)), "rho": float(c.gains.rho),
                         "rho_max": float(rho_max(c.gains, c.kb, e1_0))},
        "lemma1_bounds": {"e1_m": float(lb.e1), "e2_m_per_s": float(lb.e2), "s_m_per_s": float(lb.s)},
        "theorem1": {"norm_P": float(th.norm_P), "margin": float(th.margin), "holds": bool(th.holds),
                     "boundary_layer_slowest_rate_per_tau": float(th.eig_max)},
    }, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="phajax", description="Differentiable simulator of a pump-controlled hydraulic actuator.")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    s = sub.add_parser("simulate", help="run one case; writes metrics.json and trajectory.npz")
    s.add_argument("case", help="TOML case file")
    s.add_argument("--out", required=True, help="output folder")
    s.set_defaults(func=_cmd_simulate)
    r = sub.add_parser("reproduce", help="reproduce the paper: paper-sim (section 5.1)")
    r.add_argument("what", choices=["paper-sim"])
    r.add_argument("--out", default="out/paper-sim", help="output folder (default out/paper-sim)")
    r.add_argument("--T", type=float, default=None, help="horizon [s] (default 20; shorter for a smoke run)")
    r.set_defaults(func=_cmd_reproduce)
    c = sub.add_parser("conditions", help="Lemma 1, condition (38) and Theorem 1 for an SPC case")
    c.add_argument("case")
    c.set_defaults(func=_cmd_conditions)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except CaseError as err:
        print(f"phajax: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
