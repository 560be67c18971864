//! The application layer of matchpolicy: the binaries (`src/bin/`) and
//! the glue they share, over the library crates (`mp-ingest`, `mp-infer`,
//! `mp-viz`, `mp-datasets`, all peers over `mp-library`).
//!
//! - [`episode`]: one recording through the policy (read, observe,
//!   predict), shared by `mp-infer` and the Python bindings.

//! - [`csv`]: the predictions CSV (`mp-infer --csv`, `mp-serve replay`).
//! - [`serve`]: `mp-serve`'s protocol, server and replay client.
//! - [`progress`]: the batch binaries' progress bar and the lines above it.
//! - `recording` (with the `rerun` feature): camera frames as the viewer
//!   crate draws them.

pub mod csv;
pub mod episode;
pub mod progress;
#[cfg(feature = "rerun")]
pub mod recording;
pub mod serve;

pub use csv::write_csv;
pub use episode::{infer_log, observation_frames};
