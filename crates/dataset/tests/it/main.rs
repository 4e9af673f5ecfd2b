//! quovla-dataset's integration tests, one test binary. `common` (a small spec, episodes
//! with PNG frames, temp folders) and `support` (a realistic synthetic dataset, ways to
//! damage files) are shared; the Python checkers and the LeRobot fixture stay in `tests/`
//! (`check_lerobot_layout.py`, `fixtures/`).

mod common;
mod support;

mod chunk;
mod chunk_size;
mod lerobot_fixture;
mod pyarrow_layout;
mod restats;
mod roundtrip;
mod schemas;
mod speed;
mod validate;
mod video;
