"""scipy's linear_sum_assignment, without the rest of scipy.optimize.

`from scipy.optimize import linear_sum_assignment` runs scipy.optimize's package init, which loads
scipy.linalg, scipy.sparse and scipy's own OpenBLAS: about 49 MB of resident memory in every agent
process, for a function that lives alone in one compiled module (`scipy/optimize/_lsap*.so`, which
needs only numpy). On one machine running 50 agents that is 2.4 GB. So the agents' methods load
that module by itself; where it cannot be found (another scipy layout) the public import is used.
`tests/test_per_robot.py` holds the two equal.
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import pathlib


def _load():
    spec = importlib.util.find_spec("scipy")
    if spec is not None and spec.origin is not None:
        folder = pathlib.Path(spec.origin).parent / "optimize"
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = folder / f"_lsap{suffix}"
            if path.is_file():
                try:
                    loader = importlib.machinery.ExtensionFileLoader("scipy.optimize._lsap", str(path))
                    module = importlib.util.module_from_spec(
                        importlib.util.spec_from_file_location("scipy.optimize._lsap", path, loader=loader))
                    loader.exec_module(module)
                    return module.linear_sum_assignment
                except (ImportError, AttributeError, OSError):
                    break
    from scipy.optimize import linear_sum_assignment as public

    return public


linear_sum_assignment = _load()
