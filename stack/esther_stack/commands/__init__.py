"""CLI command modules; each registers its commands on ``esther_stack.cli.app`` when imported."""

COMMAND_MODULES: tuple[str, ...] = (
    "bench_bus", "record", "bench_feeder", "rig", "bench_chair", "fusion", "stroke", "base",
    "bench_render", "match", "deploy", "certs", "ops", "bench_world", "faults", "soak")
