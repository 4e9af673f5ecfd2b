//! quovla's policy server: a trained checkpoint behind openpi's WebSocket protocol, so that
//! `openpi_client.WebsocketClientPolicy` (a robot, a LIBERO or MetaWorld evaluation script)
//! runs a quovla policy unchanged.
//!
//! - [`msgpack`]: the MessagePack values of the wire, decoded without trusting lengths.
//! - [`numpy`]: numpy arrays in openpi_client's `msgpack_numpy` form.
//! - [`observation`]: which observation key feeds which policy input, and the checks.
//! - [`server`]: the listener, the connections and the batching inference worker.
//! - [`latency`]: percentiles of recent requests.
//!
//! The protocol is in `docs/serve.md`.

pub mod latency;
pub mod msgpack;
pub mod numpy;
pub mod observation;
pub mod server;

pub use observation::{ObsMap, ObsMapError};
pub use server::{LogSink, ServeOptions, Server};

/// What stops a server from starting.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The address could not be bound or listened on.
    #[error("listening: {0}")]
    Bind(std::io::Error),
    /// A thread could not be started.
    #[error("starting a thread: {0}")]
    Thread(std::io::Error),
    /// Options that do not fit the policy.
    #[error("{0}")]
    Options(String),
}
