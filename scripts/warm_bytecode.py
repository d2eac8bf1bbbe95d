"""Writes the bytecode (.pyc) of what gear's processes import, once, at install.

This machine sets PYTHONDONTWRITEBYTECODE=1, and uv installs without bytecode, so
without a step like this every process (each `gear` command, Dask worker, Prefect and
MLflow server, test process) compiles torch, Prefect and MLflow from source again: 28 s
to import gear's flow against 11 s. `compileall` over site-packages did it too, but it
compiles all 24,700 files (moto's, sympy's, OpenGL's, the packages' own tests) for about
190 s of CPU; importing what the processes import compiles only those. The Makefile also
clears PYTHONDONTWRITEBYTECODE for its recipes, so anything imported later that is not
listed here is compiled and cached on first use. A package gear cannot run without
(REQUIRED) that does not import fails the step, and so the install.

Run by `make install` (the venv's python): `python scripts/warm_bytecode.py`.
"""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT_PACKAGES = ("gear_core", "envs", "infra", "tasks", "flows", "gear_testing")
# what the other processes import (Prefect's API server, MLflow's tracking server, Dask's
# scheduler and workers, the RL baselines, the tests' servers and browser), in two groups
# imported side by side in two processes (the 2 cores), then gear's own modules
GROUPS = {
    "learning": ("torch", "torch._dynamo", "torch.optim", "stable_baselines3", "mujoco", "gymnasium", "cv2",
                 "matplotlib.pyplot", "pandas", "pyarrow.parquet", "boto3", "moto.server", "playwright.sync_api",
                 "pytest", "xdist"),
    "services": ("prefect", "prefect.server.api.server", "prefect.testing.utilities", "prefect_dask", "mlflow",
                 "mlflow.server", "mlflow.server.fastapi_app", "mlflow.pyfunc", "distributed",
                 "distributed.cli.dask_scheduler", "distributed.cli.dask_worker", "fastapi", "uvicorn", "psutil"),
}
# a package gear cannot run without: failing to import it fails the install
REQUIRED = ("torch", "prefect", "mlflow", "mujoco", "gymnasium", "pandas", "pyarrow.parquet", "cv2", "boto3")


def project_modules() -> list[str]:
    names = []
    for package in PROJECT_PACKAGES:
        names.append(package)
        for info in pkgutil.walk_packages([str(ROOT / package)], prefix=f"{package}."):
            names.append(info.name)
    return names


def import_all(names) -> list[str]:
    """Imports each of ``names`` (bytecode written as it goes); those that fail, with why."""
    failed = []
    for name in names:
        try:
            importlib.import_module(name)
        except Exception as exc:  # noqa: BLE001 - an optional import missing only costs its compile later
            failed.append(f"{name} ({type(exc).__name__}: {exc})")
    return failed


def main(argv: list[str]) -> int:
    sys.dont_write_bytecode = False  # whatever the environment says: writing it is this script's job
    warnings.simplefilter("ignore")  # the packages' import-time deprecation notes are not this step's business
    sys.path.insert(0, str(ROOT))
    if argv[:1] == ["--group"]:
        failed = import_all(GROUPS[argv[1]])
        if failed:
            print(f"not importable here: {', '.join(failed)}")
        broken = [f for f in failed if f.split(" ")[0] in REQUIRED]
        return 1 if broken else 0  # the install is broken: make stops here
    started = time.perf_counter()
    groups = [subprocess.Popen([sys.executable, __file__, "--group", g]) for g in GROUPS]  # each writes its own
    codes = [p.wait() for p in groups]
    failed = import_all(project_modules())
    print(f"bytecode written for {len(sys.modules)} modules of gear and more of its stack in "
          f"{time.perf_counter() - started:.0f} s" + (f"; not importable here: {', '.join(failed)}" if failed else ""))
    return max(codes)


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
