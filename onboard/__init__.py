"""coophaul onboard runtime: the per-truck leaf package.

Imports no torch and nothing from the other coophaul packages. Its rooms, each importing only those
above it:

* :mod:`onboard.contract` — what both sides of a wire or of a model agree on: the site map, the
  action set, the observation encoding, the messages, the CAN schema;
* :mod:`onboard.links` — CAN and MAVLink, behind one ``Link``;
* :mod:`onboard.bundle` — signed model bundles, their verification and install;
* :mod:`onboard.estimation` — the pose and peer filters, map-matching;
* :mod:`onboard.control` — every tick: path following, drive profile, safety, standoffs;
* :mod:`onboard.decider` — every decision step: the actor, task belief, standstill, capacity hold;
* :mod:`onboard.runtime` — the process: its loop, options, measurements, pacing and scheduling.

:mod:`onboard.errors` is the one error tree they all raise from; ``sites/`` holds the shipped site maps.
"""

__version__ = "0.1.0"
