"""MASK reproduction harness: environments, MASK and baselines, tracked runs, sweeps, studies, figures."""

from __future__ import annotations

import importlib.util as _importlib_util
import os as _os
import sys as _sys
from pathlib import Path as _Path

# MLflow (>= 3.2) sends anonymous usage telemetry by default. A research tool should not do that on its
# users' behalf: it is off unless the user opts in with MASK_MLFLOW_TELEMETRY=1.
if _os.environ.get("MASK_MLFLOW_TELEMETRY", "0") not in ("1", "true", "yes"):
    _os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    _os.environ.setdefault("DO_NOT_TRACK", "true")

__version__ = "0.1.0"


def _source_checkout_baselines() -> None:
    """The baseline declarations are the package ``mask.baselines``. An installed wheel holds them as
    ``mask/baselines/`` (pyproject: package-dir ``mask.baselines = "baselines"``), so that no top-level
    ``baselines`` package is installed. In a source checkout (PYTHONPATH, a Ray job's working_dir) they are
    the repository's ``baselines/`` folder beside ``mask/``: register that folder as ``mask.baselines``."""
    name = __name__ + ".baselines"
    here = _Path(__file__).resolve().parent
    if name in _sys.modules or (here / "baselines" / "__init__.py").is_file():
        return
    src = here.parent / "baselines"
    if not (src / "__init__.py").is_file():
        return
    spec = _importlib_util.spec_from_file_location(
        name, src / "__init__.py", submodule_search_locations=[str(src)]
    )
    module = _importlib_util.module_from_spec(spec)
    _sys.modules[name] = module
    spec.loader.exec_module(module)


_source_checkout_baselines()
