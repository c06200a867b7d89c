"""itsobs-mesh: resilient distributed state estimation of human-driven vehicles by a network of AVs.

The package root is the pure, I/O-free math core (models, scenario, network, observability,
redundancy, design, observer, simulate).  Zenoh, Rerun and subprocesses live only in
``itsobs_mesh.runtime``; importing this package never imports them.
"""

__version__ = "0.1.0"
