"""Workflows built from the package: the demo's step registry (jaxdrive.workflows.demo)."""
