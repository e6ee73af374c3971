"""Pure JAX kernels of jaxdrive (installed as ``jaxdrive.kernels``); they know nothing of the layer above."""
