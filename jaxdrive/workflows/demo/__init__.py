"""Temporary re-export."""
from jaxdrive.workflows.demo.run import *  # noqa: F401,F403
