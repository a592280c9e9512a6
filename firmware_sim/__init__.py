"""The simulated physical site and each truck's low-level firmware, for software-in-the-loop runs.

* :mod:`firmware_sim.world` — ground truth: a kinematic bicycle per truck on the site's map,
  the excavator and the fill area (service on ground truth), loads delivered, separation.
* :mod:`firmware_sim.firmware` — one truck's firmware: controls off until armed, watchdog
  brake, e-stop latch, rate-limited drive, noisy odometry and position fixes at their rates.
* :mod:`firmware_sim.server` — the world process, ``python -m firmware_sim``: serves every
  truck's firmware link (CAN through the slcan hub, or signed MAVLink on 127.0.0.1) in real time.
* :mod:`firmware_sim.sil` — a whole SIL run: hub, world and one runtime process per truck.

May import :mod:`onboard` (the schema, the site, the drive profile); nothing imports this package
onboard.
"""
