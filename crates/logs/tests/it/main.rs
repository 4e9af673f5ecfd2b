//! quovla-logs' integration tests, one test binary: `samples` (every shared sample log
//! against independent readers) and `damage` (damaged and hostile input).

mod damage;
mod samples;
