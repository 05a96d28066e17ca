"""The package as a user installs it: build the wheel, install it in a fresh virtual environment, and run the
installed `mask` command outside the repository (no PYTHONPATH, another working directory).

How the environment is made (fast and offline): `python -m venv --without-pip` from this interpreter, then a
`.pth` file in its site-packages naming this interpreter's site-packages, so that the third-party dependencies
(torch, ray, mlflow, ...) are found without downloading them; the wheel itself is installed with
`pip --python <venv> install --no-deps`. Only directories named in a `.pth` file are added: the `.pth` files
inside them (e.g. this checkout's editable install) are not processed, so the `mask` the venv imports is the
wheel's. The wheel is built with `--no-build-isolation` (the setuptools of this environment, no download) from a
copy of the source files, so the checkout gets no build/ or egg-info folders.
"""

from __future__ import annotations

import email
import os
import shutil
import site
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.packaging


def run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(c) for c in cmd],
        capture_output=True,
        text=True,
        timeout=kw.pop("timeout", 300),
        check=False,
        **kw,
    )


def test_package_list_matches_the_tree():
    """pyproject lists every package explicitly (mask.baselines and mask.studies are mapped folders)."""
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    tree = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "mask").rglob("__init__.py")}
    assert set(cfg["packages"]) == tree | {"mask.baselines", "mask.studies"}
    assert cfg["package-dir"] == {"mask.baselines": "baselines", "mask.studies": "studies"}


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    from importlib import metadata

    try:
        st = tuple(int(x) for x in metadata.version("setuptools").split(".")[:1])
    except metadata.PackageNotFoundError:
        st = (0,)
    if st < (77,):  # the dev extra installs it (make setup); a build without isolation needs it here
        pytest.skip(
            "building the wheel offline needs setuptools>=77 in this environment (pip install -e '.[dev]')"
        )
    tmp = tmp_path_factory.mktemp("pkg")
    src = tmp / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "runs")
    for name in ("mask", "baselines", "studies"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    out = run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            tmp / "dist",
            src,
        ]
    )
    assert out.returncode == 0, out.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("mask_repro-*.whl")

    venv = tmp / "venv"
    out = run([sys.executable, "-m", "venv", "--without-pip", venv])
    assert out.returncode == 0, out.stderr
    py = venv / "bin" / "python"
    purelib = Path(run([py, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    (purelib / "_outer_site_packages.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    out = run(
        [sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q", wheel]
    )
    assert out.returncode == 0, out.stderr[-3000:]

    work, home = tmp / "work", tmp / "home"
    work.mkdir()
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in ("PYTHONPATH", "MLFLOW_TRACKING_URI", "RAY_ADDRESS", "VIRTUAL_ENV")
    }
    env.update(MASK_HOME=str(home), MASK_PROGRESS_INTERVAL="5", PATH=f"{venv / 'bin'}:{env.get('PATH', '')}")
    return {
        "wheel": wheel,
        "venv": venv,
        "py": py,
        "purelib": purelib,
        "work": work,
        "home": home,
        "env": env,
    }


def test_wheel_contents_and_metadata(installed):
    names = set(zipfile.ZipFile(installed["wheel"]).namelist())
    tops = {n.split("/")[0] for n in names}
    assert tops == {"mask", next(t for t in tops if t.endswith(".dist-info"))}, (
        tops
    )  # no top-level `baselines`
    for f in ("qmix", "riskq", "masia", "random_k"):
        assert f"mask/baselines/{f}.py" in names
    for f in (
        "fig2_hallway_group",
        "fig3_macf",
        "fig4_k_ablation",
        "ablation_mask_losses",
        "study_alpha",
        "study_lambda_repr",
        "smoke",
    ):
        assert f"mask/studies/{f}.toml" in names
    assert not any(n.startswith("mask/studies/runs") for n in names)
    assert any(n.startswith("mask/reports/reference_curves/") and n.endswith(".csv") for n in names)
    dist = next(t for t in tops if t.endswith(".dist-info"))
    assert f"{dist}/licenses/LICENSE" in names
    meta = email.message_from_bytes(zipfile.ZipFile(installed["wheel"]).read(f"{dist}/METADATA"))
    assert meta["License-Expression"] == "MIT"
    requires = meta.get_all("Requires-Dist")
    names_req = {
        r.split(";")[0].split("[")[0].split(">")[0].split("=")[0].split("<")[0].strip().lower()
        for r in requires
    }
    assert {"torch", "ray", "mlflow", "optuna", "sqlalchemy", "filelock", "pettingzoo"} <= names_req
    assert not any("tune" in r for r in requires)
    assert any("ray[client,default]" in r and "cluster" in r for r in requires), requires
    assert "cluster" in meta.get_all("Provides-Extra")


def test_installed_mask_command(installed):
    env, work, py = installed["env"], installed["work"], installed["py"]
    mask = installed["venv"] / "bin" / "mask"
    code = (
        "import importlib.util, mask, mask.baselines.qmix as q; print(mask.__file__); print(q.__file__); "
        "print(importlib.util.find_spec('baselines'))"
    )
    out = run([py, "-c", code], cwd=work, env=env)
    assert out.returncode == 0, out.stderr
    mask_file, qmix_file, top = out.stdout.split()
    assert Path(mask_file).is_relative_to(installed["purelib"]) and Path(qmix_file).is_relative_to(
        installed["purelib"]
    )
    assert top == "None"  # nothing named `baselines` is installed

    out = run([mask, "--version"], cwd=work, env=env)
    assert out.returncode == 0 and "0.1.0" in out.stdout
    out = run([mask, "algorithms"], cwd=work, env=env)
    assert out.returncode == 0 and "random_k:" in out.stdout
    # the declared experiments are found: the default set and a `studies/...` path, inside the package
    out = run([mask, "reproduce", "--profile", "nope"], cwd=work, env=env)
    assert (
        out.returncode == 2 and "no profile 'nope'" in out.stderr and str(installed["purelib"]) in out.stderr
    )
    out = run([mask, "reproduce", "--profile", "nope", "studies/fig2_hallway_group.toml"], cwd=work, env=env)
    assert out.returncode == 2 and "declared: paper, quick, short" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.slow
def test_installed_mask_reproduce_runs(installed):
    """Two tiny runs through a local Ray, from the installed package (Ray's workers import it too)."""
    env, work = installed["env"], installed["work"]
    out = run(
        [
            installed["venv"] / "bin" / "mask",
            "reproduce",
            "--profile",
            "smoke",
            "--num-cpus",
            "2",
            "studies/smoke.toml",
        ],
        cwd=work,
        env=env,
        timeout=600,
    )
    print(out.stdout[-3000:])
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert "2 runs: 0 already finished, 2 to run" in out.stdout and "summary: 2 runs" in out.stdout
    assert "2 finished" in out.stdout
    assert (installed["home"] / "runs" / "mlflow.db").is_file()
    assert not any(work.iterdir())  # nothing written in the working directory
    code = (
        "from mask import schema, store, tracking; c = store.client(); "
        "e = c.get_experiment_by_name('smoke'); rs = tracking.search_runs(e.experiment_id); "
        "print(sorted(r.info.status for r in rs), {r.data.tags[schema.TAG_GIT_COMMIT] for r in rs})"
    )
    out = run([installed["py"], "-c", code], cwd=work, env=env)
    assert out.stdout.strip() == "['FINISHED', 'FINISHED'] {'unknown'}", out.stdout + out.stderr
