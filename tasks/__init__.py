"""Prefect tasks. Importing the package imports the part modules $GEAR_PARTS names
(infra.plugins), so every process that runs tasks knows the same parts."""

from infra.plugins import load_part_modules

load_part_modules()
