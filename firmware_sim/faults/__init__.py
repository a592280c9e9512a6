"""The fault campaign: faults injected at the link boundary, in the world, or by killing processes, never in the
runtime.

* :mod:`.rows` names the faults (a grid row each) and the default and quick grids;
* :mod:`.lockstep_faults` models them on the lockstep's simulated clock (:class:`firmware_sim.lockstep.Wire`),
  deterministically by seed, and measures each run's safety claim;
* :mod:`.tap` is the process that sits on a real link: a pty between the slcan hub and one runtime, or a UDP relay
  on 127.0.0.1 between the MAVLink runtimes, their peers and their firmware;
* :mod:`.sil_faults` runs a real SIL with the taps in place and the kills done from outside;
* :mod:`.campaign` runs the grid, resumably, and writes the table (Markdown, JSON, PNG);
* :mod:`.outcome` is one run's record; :mod:`.probe` holds the what-ifs behind the findings (one path only, other
  peer-tracker settings, the CAN counter check under replays).
"""
