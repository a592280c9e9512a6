"""What a truck believes about its own task state: loaded, in service, loads delivered.

The message schema carries no payload sensor (FirmwareStatus has no "bed loaded" field), so
the runtime infers its load the way the environment defines it (``trainer/env/vector.py``,
step 4), counting its own decision steps:

* an empty truck that decides while standing at the excavator starts being loaded, a loaded
  one at the fill area starts dumping; it is *in service* for ``load_steps`` / ``dump_steps``
  decision steps, during which it waits whatever its actor says;
* at the decision that ends the service it is loaded (or has delivered one load, now empty);
* a service counts only while the truck is still at the node at each of its decisions: one that finds
  it elsewhere ends the service with nothing done, as the world aborts a service when the truck leaves
  before its time (the estimate that said "at the node" may have been wrong: after a stall of the
  truck's computer its firmware drove on, and the backlog of fixes moved the estimate only then).

The simulated world loads and dumps by the same rule on ground truth (a truck standing at the
node for that long), with a margin, so belief and ground truth agree as long as the truck
really stands where it believes it does; the SIL reports both so that a disagreement shows.
"""

from __future__ import annotations

from dataclasses import dataclass

from onboard.contract.site import Site


@dataclass
class TaskBelief:
    """One truck's load state; advance it once per decision step with :meth:`on_decision`."""

    loaded: bool = False
    service_left: int = 0  # decision steps of loading or dumping still to wait
    delivered: int = 0  # loads this truck has dumped
    aborted: int = 0  # services ended with nothing done: the truck was no longer at the node

    @property
    def in_service(self) -> bool:
        return self.service_left > 0

    def on_decision(self, site: Site, cell: int, at_node: bool) -> str | None:
        """Advance by one decision step taken in ``cell``; returns "loaded"/"dumped" when a service ends.

        ``at_node`` says the truck really stands at the cell's centre (not merely map-matched to
        it while still approaching): only then does a service start, as the excavator would not
        load a truck that is not under it, and only while it stays true does the service go on.
        """
        g = site.graph
        valid = 0 <= cell < g.n_cells
        at_load, at_dump = valid and bool(g.load_cells[cell]), valid and bool(g.dump_cells[cell])
        event = None
        if self.service_left > 0 and not at_node:
            self.service_left = 0  # not there after all: nothing loaded or dumped
            self.aborted += 1
        elif self.service_left > 0:
            self.service_left -= 1
            if self.service_left == 0:
                if at_load:
                    self.loaded, event = True, "loaded"
                elif at_dump:
                    self.loaded, event = False, "dumped"
                    self.delivered += 1
        if self.service_left == 0 and at_node:
            if at_load and not self.loaded:
                self.service_left = site.task.load_steps
            elif at_dump and self.loaded:
                self.service_left = site.task.dump_steps
        return event
