//! The shared data model of matchpolicy.
//!
//! Every other crate speaks in these types, so that a cloud segmented by
//! `ingest`, stored in the demo library and registered by `infer` is the
//! same value throughout:
//!
//! - [`cloud`]: [`PointCloud`], positions with optional colors and normals.
//! - [`voxel`]: voxel-grid downsampling (centroid and mean color per voxel).
//! - [`pose`]: rigid poses as [`Pose`] (`Isometry3<f64>`) and their 4×4 form.
//! - [`ply`]: PLY read/write, to exchange clouds with Open3D and other tools.
//! - [`phase`]: [`Phase`], pick / preplace / place.
//! - [`demo`]: a demonstration sample `(P_a, P_b, T_a, T_b, key)`.
//! - [`store`]: the Parquet demo library (append-only, locked, atomic).
//! - [`store_error`]: [`StoreError`](store_error::StoreError), why the library could not be read or written.
//! - [`predictions`]: the policy's output as Parquet (`mp-infer --out`).
//! - [`report`]: errors as one line, each cause said once.
//! - [`io_error`]: [`IoError`], the one shape of a failed file operation.
//! - `thrift_bounds` (private): a Parquet file's stated sizes checked against its bytes before the parquet crate reads it.

pub mod cloud;
mod columns;
pub mod demo;
pub mod io_error;
pub mod phase;
pub mod ply;
pub mod pose;
pub mod predictions;
pub mod report;
pub mod store;
pub mod store_error;
mod thrift_bounds;
pub mod voxel;

pub use cloud::{CloudError, PointCloud};
pub use demo::{DemoSample, key_for};
pub use io_error::IoError;
pub use phase::Phase;
pub use ply::PlyError;
pub use pose::Pose;
pub use voxel::voxel_downsample;
