"""What both sides of a wire or of a model agree on: the site map and its cell graph, the action set, the
observation encoding, the messages and their rate table, the CAN schema (``coophaul.dbc``), and when a drained
message was sent.

The trainer, the firmware simulation and the truck build on these and on nothing else of each other's."""
