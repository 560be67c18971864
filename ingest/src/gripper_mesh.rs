//! The profile's `gripper_mesh`: a CAD or URDF mesh (OBJ, STL or PLY, in
//! metres, in the TCP frame) turned into the gripper model cloud that pick
//! samples store as `P_a`.
//!
//! A mesh's vertices are no cloud: a CAD finger is a handful of vertices on
//! its corners and none on its faces. The surface is sampled instead, on a
//! barycentric grid per triangle no coarser than 2 mm, then thinned to one
//! point per 2 mm voxel (the built-in gripper's spacing, well under the
//! registration's 4 mm), so the cloud's density follows the surface, not
//! the triangulation. A PLY without faces is taken as the cloud it is.

use std::path::{Path, PathBuf};

use mp_library::PointCloud;

/// Spacing of the surface samples, metres.
pub const SAMPLE_STEP: f64 = 0.002;

/// A gripper this wide is not in metres (URDF meshes are often in
/// millimetres, scaled by the URDF).
const MAX_EXTENT: f64 = 1.0;

/// Samples at most; a finer mesh than this is no gripper.
const MAX_SAMPLES: usize = 5_000_000;

#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    #[error("{path}: unknown mesh format (expected .obj, .stl or .ply)")]
    UnknownFormat { path: PathBuf },
    #[error("{path}: {reason}")]
    Read { path: PathBuf, reason: String },
    #[error("{path}: the mesh has no points")]
    Empty { path: PathBuf },
    #[error("{path}: face {face} refers to vertex {vertex}, but the mesh has {vertices}")]
    BadIndex {
        path: PathBuf,
        face: usize,
        vertex: usize,
        vertices: usize,
    },
    #[error(
        "{path}: the mesh spans {extent:.1} units; the profile expects metres in the TCP frame (a mesh in millimetres?)"
    )]
    NotMetres { path: PathBuf, extent: f64 },
    #[error("{path}: the mesh would give more than {MAX_SAMPLES} surface samples at {SAMPLE_STEP} m")]
    TooLarge { path: PathBuf },
}

/// Reads the mesh at `path` and samples its surface.
pub fn load(path: &Path) -> Result<PointCloud, MeshError> {
    let read = |reason: String| MeshError::Read {
        path: path.to_owned(),
        reason,
    };
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    let (vertices, triangles): (Vec<[f32; 3]>, Vec<[usize; 3]>) = match ext.as_deref() {
        Some("obj") => {
            let options = tobj::LoadOptions {
                triangulate: true,
                single_index: true,
                ..Default::default()
            };
            let (models, _materials) = tobj::load_obj(path, &options).map_err(|e| read(e.to_string()))?;
            let (mut v, mut t) = (Vec::new(), Vec::new());
            for m in &models {
                let base = v.len();
                v.extend(m.mesh.positions.chunks_exact(3).map(|p| [p[0], p[1], p[2]]));
                t.extend(
                    m.mesh
                        .indices
                        .chunks_exact(3)
                        .map(|f| [0, 1, 2].map(|k| base + f[k] as usize)),
                );
            }
            (v, t)
        }
        Some("stl") => {
            let mut file = std::fs::File::open(path).map_err(|e| read(e.to_string()))?;
            let mesh = stl_io::read_stl(&mut file).map_err(|e| read(e.to_string()))?;
            (
                mesh.vertices.iter().map(|p| [p[0], p[1], p[2]]).collect(),
                mesh.faces.iter().map(|f| f.vertices).collect(),
            )
        }
        Some("ply") => {
            let (cloud, tris) = mp_library::ply::read_ply_mesh(path).map_err(|e| read(e.to_string()))?;
            if tris.is_empty() {
                check_extent(path, &cloud.points)?;
                return non_empty(path, PointCloud::from_points(cloud.points));
            }
            (cloud.points, tris.iter().map(|t| t.map(|i| i as usize)).collect())
        }
        _ => {
            return Err(MeshError::UnknownFormat {
                path: path.to_owned(),
            });
        }
    };
    for (face, t) in triangles.iter().enumerate() {
        if let Some(&vertex) = t.iter().find(|&&i| i >= vertices.len()) {
            return Err(MeshError::BadIndex {
                path: path.to_owned(),
                face,
                vertex,
                vertices: vertices.len(),
            });
        }
    }
    check_extent(path, &vertices)?;
    let points = sample_surface(&vertices, &triangles, SAMPLE_STEP).ok_or_else(|| MeshError::TooLarge {
        path: path.to_owned(),
    })?;
    let cloud = mp_library::voxel_downsample(&PointCloud::from_points(points), SAMPLE_STEP);
    non_empty(path, cloud)
}

fn non_empty(path: &Path, cloud: PointCloud) -> Result<PointCloud, MeshError> {
    if cloud.points.is_empty() {
        return Err(MeshError::Empty {
            path: path.to_owned(),
        });
    }
    Ok(cloud)
}

fn check_extent(path: &Path, points: &[[f32; 3]]) -> Result<(), MeshError> {
    let mut extent = 0.0f64;
    for a in 0..3 {
        let (lo, hi) = points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p[a] as f64), hi.max(p[a] as f64))
            });
        if hi >= lo {
            extent = extent.max(hi - lo);
        }
    }
    if !extent.is_finite() || extent > MAX_EXTENT {
        return Err(MeshError::NotMetres {
            path: path.to_owned(),
            extent,
        });
    }
    Ok(())
}

/// Points on every triangle at barycentric steps of at most `step` along
/// its longest edge (corners and edges included, so thin slivers still
/// leave their outline); `None` past `MAX_SAMPLES`.
fn sample_surface(vertices: &[[f32; 3]], triangles: &[[usize; 3]], step: f64) -> Option<Vec<[f32; 3]>> {
    let v = |i: usize| {
        let p = vertices[i];
        [p[0] as f64, p[1] as f64, p[2] as f64]
    };
    let dist = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let mut out = Vec::new();
    for t in triangles {
        let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
        let longest = dist(a, b).max(dist(b, c)).max(dist(a, c));
        let n = (longest / step).ceil().max(1.0);
        if !n.is_finite() || (n + 1.0) * (n + 2.0) / 2.0 + out.len() as f64 > MAX_SAMPLES as f64 {
            return None;
        }
        let n = n as usize;
        for i in 0..=n {
            for j in 0..=n - i {
                let (u, w) = (i as f64 / n as f64, j as f64 / n as f64);
                let s = 1.0 - u - w;
                let p = [0, 1, 2].map(|k| (s * a[k] + u * b[k] + w * c[k]) as f32);
                out.push(p);
            }
        }
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 × 2 × 1 cm box as 12 triangles.
    fn cuboid() -> (Vec<[f32; 3]>, Vec<[usize; 3]>) {
        let (x, y, z) = (0.04f32, 0.02f32, 0.01f32);
        let v = vec![
            [0.0, 0.0, 0.0],
            [x, 0.0, 0.0],
            [x, y, 0.0],
            [0.0, y, 0.0],
            [0.0, 0.0, z],
            [x, 0.0, z],
            [x, y, z],
            [0.0, y, z],
        ];
        let quads = [
            [0, 3, 2, 1],
            [4, 5, 6, 7],
            [0, 1, 5, 4],
            [1, 2, 6, 5],
            [2, 3, 7, 6],
            [3, 0, 4, 7],
        ];
        let t = quads
            .iter()
            .flat_map(|q| [[q[0], q[1], q[2]], [q[0], q[2], q[3]]])
            .collect();
        (v, t)
    }

    fn write_obj(path: &Path) {
        let (v, t) = cuboid();
        let mut s = String::from("# cuboid\no box\n");
        for p in &v {
            s += &format!("v {} {} {}\n", p[0], p[1], p[2]);
        }
        for f in &t {
            s += &format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1);
        }
        std::fs::write(path, s).expect("write obj");
    }

    fn write_stl(path: &Path) {
        let (v, t) = cuboid();
        let tris: Vec<stl_io::Triangle> = t
            .iter()
            .map(|f| stl_io::Triangle {
                normal: stl_io::Normal::new([0.0, 0.0, 0.0]),
                vertices: f.map(|i| stl_io::Vertex::new(v[i])),
            })
            .collect();
        let mut file = std::fs::File::create(path).expect("create stl");
        stl_io::write_stl(&mut file, tris.iter()).expect("write stl");
    }

    fn write_ply(path: &Path) {
        let (v, t) = cuboid();
        let mut s = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
            v.len(),
            t.len()
        );
        for p in &v {
            s += &format!("{} {} {}\n", p[0], p[1], p[2]);
        }
        for f in &t {
            s += &format!("3 {} {} {}\n", f[0], f[1], f[2]);
        }
        std::fs::write(path, s).expect("write ply");
    }

    #[test]
    fn obj_stl_and_ply_meshes_sample_the_same_surface() {
        let dir = std::env::temp_dir().join(format!("mp-gripper-mesh-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let mut clouds = Vec::new();
        for (name, write) in [
            ("g.obj", write_obj as fn(&Path)),
            ("g.stl", write_stl),
            ("g.ply", write_ply),
        ] {
            let p = dir.join(name);
            write(&p);
            let c = load(&p).unwrap_or_else(|e| panic!("{name}: {e}"));
            clouds.push(c);
        }
        for c in &clouds {
            // Every face is covered, not just the 8 corners: each of the six
            // faces' centres has a sample within a millimetre and a half.
            for centre in [
                [0.02, 0.01, 0.0],
                [0.02, 0.01, 0.01],
                [0.02, 0.0, 0.005],
                [0.02, 0.02, 0.005],
                [0.0, 0.01, 0.005],
                [0.04, 0.01, 0.005],
            ] {
                let near = c.points.iter().any(|p| {
                    (0..3)
                        .map(|k| (p[k] as f64 - centre[k]).powi(2))
                        .sum::<f64>()
                        .sqrt()
                        < 0.0015
                });
                assert!(near, "no sample near face centre {centre:?}");
            }
            // And nothing off the surface: every sample lies on a face, or
            // (a voxel's centroid where two faces meet) within half a
            // voxel of one.
            let on_face = |p: &[f32; 3]| {
                let d = |v: f32, hi: f32| v.abs().min((v - hi).abs());
                d(p[0], 0.04).min(d(p[1], 0.02)).min(d(p[2], 0.01)) < 1.01e-3
            };
            assert!(c.points.iter().all(on_face));
        }
        // The three formats describe one mesh: one set of samples, about
        // one per 2 mm of surface (2 × 40 × 20 + 2 × 40 × 10 + 2 × 20 × 10
        // mm² = 2800 mm², 700 cells of 4 mm²).
        assert!(
            (500..1400).contains(&clouds[0].points.len()),
            "{}",
            clouds[0].points.len()
        );
        assert_eq!(clouds[0].points.len(), clouds[1].points.len());
        assert_eq!(clouds[0].points.len(), clouds[2].points.len());
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn bad_meshes_get_errors_naming_the_file() {
        let dir = std::env::temp_dir().join(format!("mp-gripper-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let unknown = dir.join("g.dae");
        std::fs::write(&unknown, "<COLLADA/>").expect("write");
        assert!(matches!(load(&unknown), Err(MeshError::UnknownFormat { .. })));
        let mm = dir.join("mm.obj");
        std::fs::write(&mm, "v 0 0 0\nv 40 0 0\nv 0 20 0\nf 1 2 3\n").expect("write");
        let e = load(&mm).expect_err("millimetres");
        assert!(matches!(e, MeshError::NotMetres { .. }), "{e}");
        assert!(e.to_string().contains("mm.obj"), "{e}");
        let bad = dir.join("bad.ply");
        std::fs::write(
            &bad,
            "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n0.01 0 0\n0 0.01 0\n3 0 1 7\n",
        )
        .expect("write");
        let e = load(&bad).expect_err("index out of range");
        assert!(
            e.to_string().contains("bad.ply") && e.to_string().contains('7'),
            "{e}"
        );
        let missing = dir.join("missing.stl");
        assert!(
            load(&missing)
                .expect_err("missing")
                .to_string()
                .contains("missing.stl")
        );
        std::fs::remove_dir_all(&dir).ok();
    }
}
