"""Numerical precision switch for entry points.

The exact volume formula (core/volume.py) and the closed-form QP want float64. JAX defaults to
float32, and turning on x64 is a process-wide setting, so the library never flips it at import;
every program of ours (nodes, CLIs, benchmarks, the test suite) calls ``enable_x64()`` first.
"""
import logging
import os

import jax


def enable_x64() -> None:
    jax.config.update("jax_enable_x64", True)


def x64_enabled() -> bool:
    return bool(jax.config.jax_enable_x64)


def warn_if_float32(logger: logging.Logger | None = None) -> None:
    if not x64_enabled():
        (logger or logging.getLogger("plcbf_ros")).warning(
            "jax_enable_x64 is off: the filter runs in float32 (volume tolerance 1e-2); "
            "call plcbf_ros.precision.enable_x64() before building filters")


# What configure_cpu_runtime puts in XLA_FLAGS when the user set none. The flags are part of the key of
# JAX's persistent compilation cache, so a process that should share compiled steps with the nodes (the
# test suite, test/conftest.py) sets the same string before its first JAX computation.
CPU_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def configure_cpu_runtime() -> None:
    """Single-threaded XLA CPU kernels (unless the user set XLA_FLAGS) and synchronous dispatch.

    The filter step is a few hundred microseconds of small ops; intra-op threading only adds
    wake-ups and, beside other ROS processes on a small machine, tail latency. Must run before
    the first JAX computation (the backend reads the flags when it starts).
    """
    os.environ.setdefault("XLA_FLAGS", CPU_XLA_FLAGS)
    # Run each step on the calling thread: the filter waits for its result anyway, and the hop to a
    # dispatch thread cost ~8 % of the highway step here (and a context switch in the latency tail).
    jax.config.update("jax_cpu_enable_async_dispatch", False)
