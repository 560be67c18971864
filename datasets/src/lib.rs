//! Synthetic data for matchpolicy's tests, benchmarks and quickstart.
//!
//! - [`rng`]: a small seeded generator, so every file is reproducible.
//! - [`mesh`]: colored triangle meshes built from boxes and cylinders, and
//!   area-uniform surface sampling.
//! - [`views`]: one-sided partial views, noise, random poses.
//! - [`pairs`]: the fixed registration benchmark set (PLY pairs with truth).

pub mod mesh;
pub mod pairs;
pub mod rng;
pub mod views;

pub use mesh::{Mesh, shape, shape_names};
pub use rng::Rng;
