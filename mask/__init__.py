"""MASK reproduction harness: environments, MASK and baselines, tracked runs, sweeps, studies, figures."""

from __future__ import annotations

import os as _os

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
    import importlib.util
    import sys
    from pathlib import Path

    name = __name__ + ".baselines"
    here = Path(__file__).resolve().parent
    if name in sys.modules or (here / "baselines" / "__init__.py").is_file():
        return
    src = here.parent / "baselines"
    if not (src / "__init__.py").is_file():
        return
    spec = importlib.util.spec_from_file_location(
        name, src / "__init__.py", submodule_search_locations=[str(src)]
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)


_source_checkout_baselines()
