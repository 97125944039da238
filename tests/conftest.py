"""Shared fixtures: small SMPL-layout model files made here (no SMPL file is committed)."""

import os

# Tests run on the CPU; keep XLA from grabbing more threads than the machine has.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# the CLI's persistent compilation cache stays out of the user's home during tests (test_serving
# turns it on in its own folders)
os.environ.setdefault("PATIENT_JAX_CACHE_DIR", "off")
# One JAX compilation cache for the whole run, shared by both xdist workers and every subprocess
# (they inherit the environment): a computation that several files compile with the same shapes
# (predict on the shipped bundle, the scene renderer, refine on the open body) is compiled once.
# The controller makes it before the workers start and removes it at the end; a folder already
# set in JAX_COMPILATION_CACHE_DIR is kept (and left in place). JAX writes an entry without a lock; a
# read that races the other worker's write of the same entry fails to deserialise, and JAX then warns
# and compiles, so the race costs a compile, never a wrong program. Every compile is kept, the small
# ones too (JAX's default keeps those over 1 s): the suite makes about 4,000 compiles under 0.2 s
# (eager operations, small helpers; 200 s of the 1,100 s it spends compiling), many of them again in
# the other worker or a subprocess. Measured on five files (test_training, test_conventions,
# test_smpl_forward, test_models_ops, test_synth_pairs): 210 s -> 172 s.
if "PYTEST_XDIST_WORKER" not in os.environ and "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    import atexit
    import shutil
    import tempfile

    _CACHE = tempfile.mkdtemp(prefix="patient-jax-test-xla-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

import numpy as np
import pytest

from smpl.testing import random_model_arrays


@pytest.fixture(scope="session")
def small_arrays():
    """Official-layout arrays of a 300-vertex random model with SMPL's tree."""
    return random_model_arrays(seed=3, num_vertices=300, num_betas=10)


@pytest.fixture(scope="session")
def small_model(small_arrays):
    import smpl

    a = small_arrays
    return smpl.BodyModel.create(
        v_template=a["v_template"], shapedirs=a["shapedirs"], j_regressor=a["J_regressor"],
        lbs_weights=a["weights"], faces=a["f"], parents=a["kintree_table"][0],
        posedirs=a["posedirs"])


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# pytest-xdist (`--dist loadfile --no-loadscope-reorder`, see pyproject.toml) hands whole files
# to the workers in collection order. The slowest files go first, so that neither worker is
# left alone with a long one at the end (xdist's own reordering, by test count, would send
# these few-but-long files last).
# About (seconds, from one full run's durations, 2026-12-23): 540, 270, 260 (its subprocesses), 135, 125, 115,
# 105, 100, 100, 70, 60, 40, 30; the rest under 30 each.
_SLOWEST_FIRST = ("test_experiments_keypoints.py", "test_pretrained.py", "test_serving.py", "test_synth_pairs.py",
                  "test_scene.py", "test_fitting.py", "test_training.py", "test_models_train.py", "test_inference.py",
                  "test_smpl_forward.py", "test_experiments_regressor.py", "test_support.py", "test_conventions.py",
                  "test_models_arch.py", "test_open_model.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order kept inside

