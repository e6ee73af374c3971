"""jaxdrive: vectorised highway traffic, planning and control (You, Lu, Filev, Tsiotras, T-ITS 2019)."""

__version__ = "0.1.0"
