"""The package's version (also `patient_jax.__version__`; keep it equal to pyproject.toml's)."""

__version__ = "0.1.0"
