"""wildnav: GNSS-free UAV localization from a downward camera against an offline map folder."""

import os

# OpenBLAS (numpy's BLAS) lets its threads spin for 2^28 cycles (~0.1 s) after each call before they sleep: in a
# flight they took the cores from ONNX Runtime's next run, ALIKED's network 70 -> 100 ms a photo. 2^4 cycles: they
# sleep at once, and a BLAS call after a pause wakes them (+1-3 ms); the per-photo median -15 % (bench/RESULTS.md
# "runtime"). Read once, when numpy is first imported, so set here before any module imports numpy; an explicit
# OPENBLAS_THREAD_TIMEOUT in the environment wins.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")

from wildnav.errors import WildnavError

__version__ = "0.1.0"
PROJECT_URL = "https://github.com/wildnav/wildnav"

__all__ = ["PROJECT_URL", "WildnavError", "__version__"]
