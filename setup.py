"""The build's one switch, ``COOPHAUL_COMPILE``: with ``1``, mypyc compiles the onboard decision path to C
extension modules (what ``tools/setup.sh --onboard`` does for a truck's install); with ``0`` or unset, the
package is pure Python, as a workstation's editable install is. Everything else is in pyproject.toml.

The compiled modules are the same source, type-checked by mypy at build time (a type error fails the build)
and checked at run time against their annotations; a decision takes 0.40× the machine instructions and
0.54–0.58× the time at the median (BENCHMARKS.md, "The records a tick builds, compiled"). A compiled module
sits beside its ``.py`` and is imported instead of it, so a compiled install is not for editing: change the
source and install again.
"""

from __future__ import annotations

import os

from setuptools import setup

# What one decision runs through (tools/bench/decision_latency.py times it): the truck's control logic and
# every onboard module it calls per tick. Not here: the process around it (onboard/runtime.py, run with
# `python -m`, which needs a source module), the bundle, the links, the site parser, the policy (onnxruntime).
DECISION_PATH = [
    "onboard/truck_runtime.py",
    "onboard/actions.py",
    "onboard/arrival.py",
    "onboard/capacity_hold.py",
    "onboard/control.py",
    "onboard/drive_profile.py",
    "onboard/estimation.py",
    "onboard/mapmatch.py",
    "onboard/messages.py",
    "onboard/observation.py",
    "onboard/runtime_stats.py",
    "onboard/safety.py",
    "onboard/standoff.py",
    "onboard/standstill.py",
    "onboard/task_belief.py",
]


def ext_modules() -> list:
    flag = os.environ.get("COOPHAUL_COMPILE", "0")
    if flag not in ("0", "1"):
        raise SystemExit(f"COOPHAUL_COMPILE: {flag!r}; 1 compiles the onboard decision path (mypyc), 0 does not")
    if flag == "0":
        return []
    from mypyc.build import mypycify  # the build requirement in pyproject.toml

    # third-party packages without type information (filterpy, onnxruntime, ...) are typed Any
    return mypycify(["--ignore-missing-imports", *DECISION_PATH], opt_level="3")


setup(ext_modules=ext_modules())
