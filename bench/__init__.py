"""Benchmarks: each module's ``main()`` prints its figures and a ratio to a baseline from the same run."""
