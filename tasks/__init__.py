"""Thin Prefect tasks over registration + storage: retries, cache keys, Ray resource options."""
