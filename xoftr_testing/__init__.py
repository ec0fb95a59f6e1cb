"""Test-only code: the parity harness against the official model and stand-ins for
missing third-party ops. Lives beside the package, not in it: `pyproject.toml` does not
install it (the wheel holds `xoftr_jax` only); the tests find it through pytest's
`pythonpath`, the tools through the repository root they insert."""
