"""Tools only the tests use: the headless browser driver (``browser``, which names the
benchmarks' own, ``benchmarks/_browser.py``), the lockstep fault matrix, the reference
delay line. Not part of the product packages."""
