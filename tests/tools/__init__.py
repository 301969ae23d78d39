"""Tools only the tests and the benchmarks use: the headless browser driver, the
lockstep fault matrix, the reference delay line. Not part of the product packages."""
