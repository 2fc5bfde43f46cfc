"""wildnav benchmarks: each ``bench/bench_<name>.py`` has a ``main()`` that prints a table (``python -m bench``)."""
