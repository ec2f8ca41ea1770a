"""The `curiosity` commands (main), the demo, and what they share with the tests and benchmarks:
a `curiosity serve` process on this machine (local) and waiting for a job (polling).

The entry points: the only package that may import service, workers and robot together."""
