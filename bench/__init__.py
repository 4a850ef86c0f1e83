"""Benchmarks against the peers; JSON out. Run through `medpnet bench ...`."""
