"""What the rig experiments share: the paper's tables and the three controllers on one rig case."""

from __future__ import annotations

import dataclasses

from .. import controllers
from .loop import RigCase

# Tables 1–3 of the paper: (MAX [mm], ISE [mm²·s], ITAE [the paper's "m·s" = our mm·s² at Ts = 1 ms])
PAPER_TABLES = {
    "case1": {"spc": (0.374, 0.029, 0.469), "rnc": (0.484, 0.086, 0.896), "bdc": (0.839, 0.322, 2.189)},
    "case2": {"spc": (0.344, 0.027, 0.460), "rnc": (0.470, 0.075, 0.862), "bdc": (0.612, 0.140, 0.859)},
    "case3": {"spc": (0.772, 0.537, 2.646), "rnc": (1.331, 2.428, 5.613), "bdc": (1.571, 3.354, 6.961)},
}
CONTROLLERS = ("spc", "rnc", "bdc")


def controller_cases(loaded, names=CONTROLLERS) -> dict:
    """The rig case for each controller: the paper's gains, with the case's h1, h2 shared by all
    ("all other parameters are chosen the same as SPC", section 5.1)."""
    out = {}
    h1, h2 = loaded.case.gains.h1, loaded.case.gains.h2
    for name in names:
        g = controllers.get(name).preset()._replace(h1=h1, h2=h2)
        out[name] = RigCase(dataclasses.replace(loaded.case, gains=g), loaded.rig.params)
    return out
