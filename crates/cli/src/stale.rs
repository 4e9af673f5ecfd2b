//! The clean-up after a killed run: before a command builds its output, the temporaries that
//! a killed process left beside the same target (as large as a dataset) are deleted, or an
//! old output it had moved aside is put back, and the user is told (crates/atomic).

use std::path::Path;

/// Cleans beside `target` and says what it did; a failure to clean is a warning, not an
/// error (the run itself does not need it).
pub fn clean_beside(target: &Path) {
    report(quovla_atomic::clean_stale(target), target);
}

/// Cleans every target inside `dir` (a run's checkpoints folder).
pub fn clean_inside(dir: &Path) {
    report(quovla_atomic::clean_stale_in(dir), dir);
}

fn report(result: Result<Vec<quovla_atomic::StaleTemp>, quovla_atomic::AtomicError>, at: &Path) {
    match result {
        Ok(done) => {
            for entry in done {
                eprintln!("note: {entry}");
            }
        }
        Err(e) => eprintln!(
            "warning: {}: could not clean up after an earlier run: {e}",
            at.display()
        ),
    }
}
