//! quovla-episodes' integration tests, one test binary: `bad_data` (damaged and hostile
//! logs), `config` (parse errors, the JSON Schema), `fixtures` (the bundled fixtures end to
//! end) and `sync`; `common` holds the synthetic logs they share.

mod common;

mod bad_data;
mod config;
mod fixtures;
mod sync;
