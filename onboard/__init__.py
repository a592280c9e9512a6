"""coophaul onboard runtime: the per-truck leaf package.

Owns what both sides of a wire or of a model must agree on: the site map
format (:mod:`onboard.site`), the observation encoding
(:mod:`onboard.observation`) and the action set (:mod:`onboard.actions`).
Imports no torch and nothing from the other coophaul packages.
"""

__version__ = "0.1.0"
