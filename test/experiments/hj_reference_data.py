"""The committed HJ kernel of test_hj_kernel.py (test/data/hj_kernel_21.npz) and its fresh-solve check.

The analytic property tests need the 21^4 kernel solved over 6 s (~50-70 s on the 2-core VM); the suite
reads it from test/data instead of solving it every run. What ties the file to the code is a fresh solve
in every run: the same grid over the first half second (``FIRST_SPEC``, ~5 s) must reproduce the values
stored at ``SAMPLE_NODES`` random grid nodes and the convergence record written with the file. Both
files come from ``compute`` of this checkout; rewrite them with

    .venv/bin/python test/experiments/hj_reference_data.py

whenever the solver setup changes (a changed solve fails the fresh check; a new ``FORMAT_VERSION`` makes
``hk.load`` reject the old kernel file).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from plcbf_ros.experiments.safe_sets import hj_kernel as hk

DATA = Path(__file__).resolve().parents[1] / "data"
KERNEL_FILE = DATA / "hj_kernel_21.npz"
FIRST_FILE = DATA / "hj_kernel_21_first_half_second.npz"

GRID = dict(a_max=0.5, radius=1.5, points=(21, 21, 21, 21), lower=(-5.0, -3.0, -2.5, -2.5),
            upper=(3.0, 3.0, 2.5, 2.5))
SPEC = hk.KernelSpec(**GRID, horizon=6.0, time_samples=7)          # the kernel of the property tests
FIRST_SPEC = hk.KernelSpec(**GRID, horizon=0.5, time_samples=3)    # the same solve, t in [-0.5, 0]
SAMPLE_NODES = 5000


def sample_index(spec=FIRST_SPEC, n=SAMPLE_NODES, seed=0):
    """``n`` distinct grid nodes (seeded) as a tuple of index arrays into values of shape spec.points."""
    flat = np.random.default_rng(seed).choice(int(np.prod(spec.points)), size=n, replace=False)
    return np.unravel_index(np.sort(flat), spec.points)


def load_first():
    """(values at sample_index(), convergence record) of the committed first-half-second solve."""
    with np.load(FIRST_FILE, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"][()]))
        values = z["values"]
    if meta["key"] != FIRST_SPEC.key() or meta["sample_nodes"] != SAMPLE_NODES:
        raise ValueError(f"{FIRST_FILE} was written for another spec: rewrite it (see {__file__})")
    return values, meta["convergence"]


def write():
    """Solve both specs with this checkout's ``compute`` and write the two files (compressed npz)."""
    from plcbf_ros.precision import enable_x64

    enable_x64()                 # as in the suite (test/conftest.py): the solve must stay float32 anyway
    first = hk.compute(FIRST_SPEC)
    np.savez_compressed(FIRST_FILE, values=first.values[sample_index()],
                        meta=np.array(json.dumps({"key": FIRST_SPEC.key(), "spec": FIRST_SPEC.as_dict(),
                                                  "sample_nodes": SAMPLE_NODES,
                                                  "convergence": first.convergence})))
    kernel = hk.compute(SPEC)
    hk.save(kernel, KERNEL_FILE)
    with np.load(KERNEL_FILE, allow_pickle=False) as z:       # the same keys, compressed (~355 KB, not 780)
        arrays = {k: z[k] for k in z.files}
    np.savez_compressed(KERNEL_FILE, **arrays)
    hk.load(KERNEL_FILE, SPEC)
    print(f"wrote {FIRST_FILE} ({first.run_time_s:.1f} s solve) and {KERNEL_FILE} ({kernel.run_time_s:.1f} s solve)")


if __name__ == "__main__":
    write()
