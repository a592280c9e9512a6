"""Import filterpy's Kalman filters without scipy.stats and scipy.ndimage: ~43 MB less on the truck.

``import filterpy.kalman`` runs ``filterpy/__init__.py``, which imports every filterpy
subpackage. Two of them pull in large parts of scipy the runtime never uses:

* ``filterpy.stats`` imports ``scipy.stats`` (and with it scipy.special, optimize, integrate,
  sparse) at module level — for one function, ``logpdf``, that only the filters'
  ``log_likelihood``/``likelihood`` properties call, which the runtime never reads;
* ``filterpy.discrete_bayes`` imports ``scipy.ndimage``.

Measured with :func:`onboard.runtime.stats.rss_mb`: scipy.stats adds 38 MB and scipy.ndimage
5 MB on top of the scipy.linalg that filterpy's filters do need — 43 MB of a 150 MB budget.

:func:`defer_filterpy_extras`, called before filterpy is imported, registers stand-ins for those
two packages that load the real modules (unmodified) the first time anything reads from them: a
call of ``filterpy.stats.logpdf``, or any other attribute (PEP 562 ``__getattr__``). filterpy
stays whole — ``kf.log_likelihood`` works, and costs the import then. If filterpy is already
imported nothing is done.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
import types
from typing import Any

# stand-in package -> the module its __init__ star-imports (filterpy's layout)
DEFERRED = {
    "filterpy.stats": "filterpy.stats.stats",
    "filterpy.discrete_bayes": "filterpy.discrete_bayes.discrete_bayes",
}


def _standin(name: str, real: str, path: str) -> types.ModuleType:
    mod = types.ModuleType(name, f"{name}, loaded on first use (onboard.estimation.filterpy_lazy)")
    mod.__path__ = [path]  # so the real submodule is found where it always is
    mod.__package__ = name

    def __getattr__(attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        value = getattr(importlib.import_module(real), attr)
        setattr(mod, attr, value)
        return value

    mod.__getattr__ = __getattr__  # type: ignore[attr-defined, method-assign]
    return mod


def _logpdf(*args: Any, **kwargs: Any) -> Any:
    return importlib.import_module(DEFERRED["filterpy.stats"]).logpdf(*args, **kwargs)


def defer_filterpy_extras() -> bool:
    """Register the stand-ins; returns whether it did (False if filterpy is imported already or absent)."""
    if "filterpy" in sys.modules:
        return False
    spec = importlib.util.find_spec("filterpy")  # a top-level find: filterpy is not imported by it
    if spec is None or not spec.submodule_search_locations:
        return False
    root = next(iter(spec.submodule_search_locations))
    for name, real in DEFERRED.items():
        path = os.path.join(root, name.rsplit(".", 1)[1])
        if not os.path.isfile(os.path.join(path, real.rsplit(".", 1)[1] + ".py")):
            return False  # not the filterpy layout this was written for: import it the ordinary way
    for name, real in DEFERRED.items():
        sys.modules[name] = _standin(name, real, os.path.join(root, name.rsplit(".", 1)[1]))
    # `from filterpy.stats import logpdf` (filterpy.kalman does) reads the name at import: give it one
    # that loads the real function when called, not when imported.
    sys.modules["filterpy.stats"].logpdf = _logpdf  # type: ignore[attr-defined]
    return True
