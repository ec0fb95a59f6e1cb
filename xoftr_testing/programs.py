"""Compiling several independent test programs at once.

XLA releases the GIL while it compiles, and the suite compiles unoptimised
(tests/conftest.py), where most of XLA's work is single-threaded: compiling the
programs of one fixture two at a time uses both cores of a 2-core machine.
Tracing and lowering stay in the calling thread (under its JAX contexts).
"""
import concurrent.futures


def compile_all(lowered: dict, workers: int = 2) -> dict:
  """`{name: jax Lowered}` -> `{name: Compiled}`, compiled `workers` at a time."""
  with concurrent.futures.ThreadPoolExecutor(workers) as pool:
    futures = {name: pool.submit(low.compile) for name, low in lowered.items()}
    return {name: future.result() for name, future in futures.items()}
