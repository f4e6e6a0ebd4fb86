"""The virtual test rig: the core closed loop as the paper's rig runs it (section 5.2).

* :mod:`.params`     the rig's parameter pytrees (sensors, actuator, hydraulics, load, input
                     disturbance) and its static :class:`~.params.RigConfig`;
* :mod:`.hydraulics` the plant between samples: the full two-chamber model, eqs. (1)–(9) with
                     relief and charge valves, or the reduced model (10), with actuator limits;
* :mod:`.sensors`    encoder quantiser, backward-difference velocity, pressure sensors, and the
                     discrete second-order Butterworth filters;
* :mod:`.loop`       the sampled-data scan: sense → observe → control → hold → integrate;
* :mod:`.case`       the ``[rig]`` section of a case file;
* :mod:`.experiment` the paper's Tables 1–3 and the three controllers on one rig case.

A new sensor model is a change to :mod:`.sensors`; a new plant a new right-hand side in
:mod:`.hydraulics`. The controllers and observers are the core's, unchanged.
"""

from .loop import RigCase, RigResult, simulate_rig  # noqa: F401
from .params import RigConfig, RigParams  # noqa: F401
