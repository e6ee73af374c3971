"""Temporary re-export."""
from jaxdrive.workflows.tune.run import *  # noqa: F401,F403
