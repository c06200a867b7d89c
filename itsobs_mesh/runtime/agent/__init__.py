"""One AV as its own OS process (docs/design.md §1, §5), in three parts:

* ``setup.py`` — what an agent is given: :class:`AgentSetup` (its scenario's part, pickled by the
  launcher) and :class:`AgentOptions` (its command line, typed);
* ``inbox.py`` and ``core.py`` — the protocol as a pure state machine (no Zenoh, no threads, an
  injected clock): ticks, neighbours' messages, liveliness and controls in; publish, final, log out;
  the AV's step itself is ``estimation/step.py``, as in ``simulate``;
* ``traffic.py`` — the same machine on a moving-traffic run (:class:`TrafficSetup`, the CI-diffusion step);
* ``node.py`` — the Zenoh process around it: samples → events, actions → puts, and
  :func:`~itsobs_mesh.runtime.agent.node.run_agent`, the entry point.

``python -m itsobs_mesh agent …`` (or ``python -m itsobs_mesh.runtime.agent …``) runs one.  Importing
this package imports neither Zenoh nor scipy; ``node`` imports Zenoh.
"""

from itsobs_mesh.runtime.agent.setup import AgentOptions, AgentSetup, load_params, load_setup
from itsobs_mesh.runtime.agent.traffic import TrafficSetup
from itsobs_mesh.runtime.process import setup_logging

__all__ = ["AgentOptions", "AgentSetup", "TrafficSetup", "load_params", "load_setup", "setup_logging"]
