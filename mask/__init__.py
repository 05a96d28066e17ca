"""MASK reproduction harness: environments, MASK and baselines, tracked runs, sweeps, studies, figures."""

from __future__ import annotations

import os as _os

# MLflow (>= 3.2) sends anonymous usage telemetry by default. A research tool should not do that on its
# users' behalf: it is off unless the user opts in with MASK_MLFLOW_TELEMETRY=1.
if _os.environ.get("MASK_MLFLOW_TELEMETRY", "0") not in ("1", "true", "yes"):
    _os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    _os.environ.setdefault("DO_NOT_TRACK", "true")

__version__ = "0.1.0"
