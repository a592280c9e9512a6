"""The ROS 2 monitor: a ground station that hears the fleet on its own link and publishes it to ROS 2.

``coophaul monitor --link can|mavlink`` listens as the ground station (CAN: one more node on the bus;
MAVLink: the ground-station port 127.0.0.1:14550, signed) to every truck's broadcast
:class:`~onboard.contract.messages.TruckState` — nothing is sent to the trucks, but for the e-stop ``--estop`` allows
(:mod:`tools.monitor.node`) — and publishes, with the topics and frames of DESIGN.md:

* ``/truck_<id>/odom`` (nav_msgs/Odometry) and ``/truck_<id>/pose`` (geometry_msgs/PoseStamped) in frame
  ``map``, child frame ``truck_<id>/base_link``, for every state heard, and the same pose as the transform
  ``map`` → ``truck_<id>/base_link`` on ``/tf`` (tf2_msgs/TFMessage);
* ``/truck_<id>/action`` (std_msgs/String): the action the truck is executing, by name (``wait``,
  ``exit_0`` …), when it changes;
* ``/site/markers`` (visualization_msgs/MarkerArray): the flow lines (single-lane roads thicker), the nodes with
  their names, each truck as an arrow (brown loaded, grey empty, red once its state is stale) with a label;
* ``/diagnostics`` (diagnostic_msgs/DiagnosticArray): one status per truck — OK, or STALE once no state has
  come for :func:`~onboard.contract.messages.stale_after_s` — with its cell, load, action, deliveries and the age.

``--record FILE.mcap`` writes every published message into an MCAP file (ros2msg schemas, CDR messages)
that Foxglove Studio or ``mcap`` tools read. The monitor is a separate process and no part of any truck:
the fleet runs the same with it or without it.
"""
