"""The benchmarks behind `fgwp-mav bench*` (commands, not library code): placement.py (`bench`),
multi.py (`bench --gateways/--end-to-end`), fleet.py and links.py (`bench-fleet`, `--links`),
service.py (`bench-service`), sim.py (`bench-sim`), soak.py (`bench-soak`); timing.py holds the
helpers they share (median and its interval, p95, timing with the garbage collector paused, CPU
share). They may import the service and the sim (.importlinter); nothing of the product imports
them but the CLI and the evaluation's network draw (placement.random_scenario)."""
