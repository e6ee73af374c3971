import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("JAXDRIVE_COMPILATION_CACHE", "off")  # hermetic: the gym constructors would turn it on

from hypothesis import settings  # noqa: E402

settings.register_profile("jaxdrive", deadline=None, max_examples=25, print_blob=True)
settings.load_profile("jaxdrive")
