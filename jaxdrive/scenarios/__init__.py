"""Scenario catalog, distributions and batches."""
from jaxdrive.scenarios.catalog import *  # noqa: F401,F403
