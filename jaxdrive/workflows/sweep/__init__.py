"""Temporary re-export."""
from jaxdrive.workflows.sweep.run import *  # noqa: F401,F403
