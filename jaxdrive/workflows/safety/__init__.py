"""Temporary re-export."""
from jaxdrive.workflows.safety.run import *  # noqa: F401,F403
