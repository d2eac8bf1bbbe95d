"""Which code wrote something: the package version and, in a git checkout, the commit.

``code_version()`` is computed once per process (two quick ``git`` calls at most, none
when git or the checkout is missing) and is safe to call anywhere: shards, label files,
``run.json`` and MLflow tags can all carry the same answer.
"""

from __future__ import annotations

import functools
import re
import subprocess
from importlib import metadata
from pathlib import Path

PACKAGE = "gear-pipeline"
SOURCE_ROOT = Path(__file__).resolve().parents[1]  # the folder holding infra/, tasks/, ...
GIT_TIMEOUT_S = 5.0


def code_version() -> dict:
    """``{"package_version", "git_commit", "git_dirty"}`` of the running code.

    ``git_commit`` is the checkout's HEAD and ``git_dirty`` whether tracked files differ
    from it, both None when the code is not run from a git checkout of its own (an
    installed wheel, a copy without ``.git``, no git on the PATH). A fresh dict each
    call; the values are read once per process."""
    return dict(_code_version())


@functools.lru_cache(maxsize=1)
def _code_version() -> tuple[tuple[str, object], ...]:
    try:
        package_version: str | None = metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:
        package_version = None
    commit, dirty = _git_state(SOURCE_ROOT)
    return (("package_version", package_version), ("git_commit", commit), ("git_dirty", dirty))


def _git(root: Path, *args: str) -> str | None:
    try:
        done = subprocess.run(["git", "--no-optional-locks", "-C", str(root), *args], capture_output=True,
                              text=True, timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):  # no git, or it hung
        return None
    return done.stdout if done.returncode == 0 else None


def _git_state(root: Path) -> tuple[str | None, bool | None]:
    """(HEAD commit, dirty) of the checkout whose top level is ``root``; (None, None) if
    ``root`` is not the top of a git checkout (the code lives inside another repository,
    e.g. a venv in someone's project, is not this code's checkout)."""
    out = _git(root, "rev-parse", "--show-toplevel", "HEAD")
    lines = (out or "").split()
    if len(lines) != 2 or Path(lines[0]).resolve() != root.resolve():
        return None, None
    status = _git(root, "status", "--porcelain", "--untracked-files=no")
    return lines[1], None if status is None else bool(status.strip())


KEY_PACKAGES = ("torch", "numpy", "prefect", "mlflow", "mujoco", "gymnasium", "pandas", "pyarrow",
                "opencv-python-headless", "boto3", "prefect-dask", "distributed")


def _name_and_version(dist: metadata.Distribution) -> tuple[str, str]:
    """A distribution's normalised name and version, from its ``.dist-info`` folder's
    name when it has one (``name-version.dist-info``: no METADATA file to parse, a
    second for 230 packages otherwise), else from its metadata."""
    path = getattr(dist, "_path", None)
    stem = getattr(path, "name", "")
    base = stem[: -len(".dist-info")] if stem.endswith(".dist-info") else ""
    if base.count("-") == 1:
        name, version = base.split("-")
        return re.sub(r"[-_.]+", "-", name).lower(), version
    return re.sub(r"[-_.]+", "-", dist.metadata["Name"] or "").lower(), dist.version


def package_versions(names: tuple[str, ...] | None = None) -> dict[str, str]:
    """``{distribution: version}`` of every installed distribution (or of ``names``;
    a missing one is left out), sorted by name."""
    if names is None:
        found = dict(_name_and_version(d) for d in metadata.distributions())
        return dict(sorted((k, v) for k, v in found.items() if k))
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return out


def provenance_tags() -> dict[str, str]:
    """MLflow tags naming the code that runs: the commit under MLflow's own key (shown
    in the run's page), whether the checkout had changes, the package version, Python
    and the key packages' versions (``gear.package.<name>``)."""
    import platform

    code = code_version()
    tags = {"gear.package_version": str(code["package_version"]), "gear.python": platform.python_version()}
    if code["git_commit"]:
        tags["mlflow.source.git.commit"] = code["git_commit"]
        tags["gear.git_dirty"] = str(bool(code["git_dirty"])).lower()
    tags |= {f"gear.package.{k}": v for k, v in package_versions(KEY_PACKAGES).items()}
    return tags


def packages_text() -> str:
    """Every installed distribution as ``name==version`` lines (``pip freeze``'s form)."""
    return "".join(f"{k}=={v}\n" for k, v in package_versions().items())
