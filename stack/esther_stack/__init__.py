"""ESTHER stack: the CLI, the harness and the benchmarks that compose the services."""
