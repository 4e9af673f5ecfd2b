//! quovla-stats' integration tests, one test binary: `numpy_reference` (against numpy's
//! results, with the repository's venv; `tests/numpy_reference.py` stays in tests/) and
//! `properties` (merge, order and normalization properties).

mod numpy_reference;
mod properties;
