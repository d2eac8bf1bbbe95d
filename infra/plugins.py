"""Parts from outside the project: ``GEAR_PARTS`` names modules (comma-separated, e.g.
``GEAR_PARTS=mylab.kde_density``) that register parts with ``gear_core.parts`` when
imported. The CLI imports them before it reads its arguments, and ``tasks`` on import, so
Dask worker processes (which inherit the environment) know the same parts."""

from __future__ import annotations

import importlib
import os

ENV_VAR = "GEAR_PARTS"


def load_part_modules(value: str | None = None) -> list[str]:
    """Imports each module named in ``value`` (default: $GEAR_PARTS); returns their names."""
    value = os.environ.get(ENV_VAR, "") if value is None else value
    names = [n.strip() for n in value.split(",") if n.strip()]
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise ImportError(f"{ENV_VAR}={value!r}: cannot import {name!r} ({exc}); give importable module "
                              "names, comma-separated") from exc
    return names
