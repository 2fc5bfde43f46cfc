"""wildnav benchmarks: each ``bench/bench_<name>.py`` has a ``main()`` that prints a table (``python -m bench``)."""

import wildnav  # noqa: F401  (before numpy: the BLAS threads' settings wildnav makes for a flight)
