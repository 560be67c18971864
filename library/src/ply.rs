//! PLY exchange, so clouds move between matchpolicy, Open3D, CloudCompare
//! and MeshLab without conversion scripts.
//!
//! Reads `ascii` and `binary_little_endian` / `binary_big_endian` files:
//! the `vertex` element's `x y z` (any numeric type), `red green blue`
//! (`uchar`, or floats in 0..1 as some tools write) and `nx ny nz`, and
//! (with [`read_ply_mesh`]) the `face` element's vertex index lists; other
//! properties and elements are skipped. Writes
//! `binary_little_endian` (or `ascii`) with float positions and normals and
//! uchar colors, which is what Open3D writes and reads.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::PointCloud;

#[derive(Debug, thiserror::Error)]
pub enum PlyError {
    #[error(transparent)]
    Io(#[from] crate::IoError),
    #[error("{path}: not a PLY file (no 'ply' magic line)")]
    NotPly { path: PathBuf },
    #[error("{path}: bad header line {line}: {reason}")]
    Header {
        path: PathBuf,
        line: usize,
        reason: String,
    },
    #[error("{path}: the vertex element has no x, y and z properties")]
    NoPositions { path: PathBuf },
    #[error("{path}: data ends early, in element '{element}' row {row}")]
    Truncated {
        path: PathBuf,
        element: String,
        row: usize,
    },
    #[error("{path}: bad ascii value '{value}' in element '{element}' row {row}")]
    BadValue {
        path: PathBuf,
        element: String,
        row: usize,
        value: String,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    fn read(self, b: &[u8], big: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut a = [0u8; $n];
                a.copy_from_slice(&b[..$n]);
                if big {
                    <$t>::from_be_bytes(a) as f64
                } else {
                    <$t>::from_le_bytes(a) as f64
                }
            }};
        }
        match self {
            Self::I8 => b[0] as i8 as f64,
            Self::U8 => b[0] as f64,
            Self::I16 => num!(i16, 2),
            Self::U16 => num!(u16, 2),
            Self::I32 => num!(i32, 4),
            Self::U32 => num!(u32, 4),
            Self::F32 => num!(f32, 4),
            Self::F64 => num!(f64, 8),
        }
    }
}

#[derive(Debug)]
enum Property {
    Scalar { name: String, ty: Scalar },
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    props: Vec<Property>,
}

#[derive(PartialEq)]
enum Format {
    Ascii,
    Binary { big: bool },
}

/// Reads the vertices of a PLY file as a cloud.
pub fn read_ply(path: impl AsRef<Path>) -> Result<PointCloud, PlyError> {
    read_ply_mesh(path).map(|(cloud, _)| cloud)
}

/// Reads a PLY file's vertices and its faces as triangles (polygons split
/// into fans); a point cloud has no faces.
pub fn read_ply_mesh(path: impl AsRef<Path>) -> Result<(PointCloud, Vec<[u32; 3]>), PlyError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| {
        PlyError::Io(crate::IoError {
            path: path.to_owned(),
            source,
        })
    })?;
    parse_ply_mesh(&bytes, path)
}

/// Parses PLY bytes; `path` only names the source in errors.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<PointCloud, PlyError> {
    parse_ply_mesh(bytes, path).map(|(cloud, _)| cloud)
}

/// [`parse_ply`], with the faces as triangles.
pub fn parse_ply_mesh(bytes: &[u8], path: &Path) -> Result<(PointCloud, Vec<[u32; 3]>), PlyError> {
    let header_err = |line: usize, reason: &str| PlyError::Header {
        path: path.to_owned(),
        line,
        reason: reason.to_owned(),
    };
    let mut pos = 0usize;
    let mut lines = Vec::new();
    loop {
        let Some(end) = bytes[pos..].iter().position(|&b| b == b'\n') else {
            return Err(if lines.is_empty() {
                PlyError::NotPly {
                    path: path.to_owned(),
                }
            } else {
                header_err(lines.len() + 1, "header has no end_header line")
            });
        };
        let line = String::from_utf8_lossy(&bytes[pos..pos + end])
            .trim_end_matches('\r')
            .trim()
            .to_owned();
        pos += end + 1;
        if lines.is_empty() && line != "ply" {
            return Err(PlyError::NotPly {
                path: path.to_owned(),
            });
        }
        let done = line == "end_header";
        lines.push(line);
        if done {
            break;
        }
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (i, line) in lines.iter().enumerate().skip(1) {
        let n = i + 1;
        let mut w = line.split_whitespace();
        match w.next() {
            Some("format") => {
                format = Some(match w.next() {
                    Some("ascii") => Format::Ascii,
                    Some("binary_little_endian") => Format::Binary { big: false },
                    Some("binary_big_endian") => Format::Binary { big: true },
                    _ => return Err(header_err(n, "unknown format")),
                })
            }
            Some("element") => {
                let name = w.next().ok_or_else(|| header_err(n, "element without name"))?;
                let count = w
                    .next()
                    .and_then(|c| c.parse().ok())
                    .ok_or_else(|| header_err(n, "element without a count"))?;
                elements.push(Element {
                    name: name.to_owned(),
                    count,
                    props: Vec::new(),
                });
            }
            Some("property") => {
                let el = elements
                    .last_mut()
                    .ok_or_else(|| header_err(n, "property before any element"))?;
                let ty = w.next().ok_or_else(|| header_err(n, "property without type"))?;
                if ty == "list" {
                    let count = w
                        .next()
                        .and_then(Scalar::parse)
                        .ok_or_else(|| header_err(n, "bad list count type"))?;
                    let item = w
                        .next()
                        .and_then(Scalar::parse)
                        .ok_or_else(|| header_err(n, "bad list item type"))?;
                    el.props.push(Property::List { count, item });
                } else {
                    let ty = Scalar::parse(ty).ok_or_else(|| header_err(n, "unknown property type"))?;
                    let name = w.next().ok_or_else(|| header_err(n, "property without name"))?;
                    el.props.push(Property::Scalar {
                        name: name.to_owned(),
                        ty,
                    });
                }
            }
            Some("comment") | Some("obj_info") | Some("end_header") | None => {}
            Some(_) => return Err(header_err(n, "unknown keyword")),
        }
    }
    let format = format.ok_or_else(|| header_err(2, "no format line"))?;
    let Some(vertex_idx) = elements.iter().position(|e| e.name == "vertex") else {
        return Err(PlyError::NoPositions {
            path: path.to_owned(),
        });
    };
    let find = |name: &str| {
        elements[vertex_idx].props.iter().position(|p| match p {
            Property::Scalar { name: n, .. } => n == name,
            _ => false,
        })
    };
    let (Some(ix), Some(iy), Some(iz)) = (find("x"), find("y"), find("z")) else {
        return Err(PlyError::NoPositions {
            path: path.to_owned(),
        });
    };
    let color_idx = match (find("red"), find("green"), find("blue")) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        _ => match (find("diffuse_red"), find("diffuse_green"), find("diffuse_blue")) {
            (Some(r), Some(g), Some(b)) => Some([r, g, b]),
            _ => None,
        },
    };
    let color_is_float = color_idx.map(|c| {
        matches!(
            elements[vertex_idx].props[c[0]],
            Property::Scalar {
                ty: Scalar::F32 | Scalar::F64,
                ..
            }
        )
    });
    let normal_idx = match (find("nx"), find("ny"), find("nz")) {
        (Some(a), Some(b), Some(c)) => Some([a, b, c]),
        _ => None,
    };

    // What the header claims must fit in what the file holds: every row
    // takes at least one byte per property (a binary scalar or list
    // count; an ascii value and its separator take two), so a count the
    // remaining bytes cannot hold is a cut-off file, found before any
    // allocation or loop is sized by it.
    let mut left = bytes.len().saturating_sub(pos);
    for el in &elements {
        if el.count == 0 {
            continue;
        }
        if el.props.is_empty() {
            return Err(header_err(
                lines.len(),
                &format!("element '{}' has rows but no properties", el.name),
            ));
        }
        let per_row: usize = el
            .props
            .iter()
            .map(|p| match (&format, p) {
                (Format::Ascii, _) => 2,
                (Format::Binary { .. }, Property::Scalar { ty, .. }) => ty.size(),
                (Format::Binary { .. }, Property::List { count, .. }) => count.size(),
            })
            .sum();
        // An ascii file's last value needs no separator after it.
        let need = el.count.saturating_mul(per_row).saturating_sub(1);
        if need > left {
            return Err(PlyError::Truncated {
                path: path.to_owned(),
                element: el.name.clone(),
                row: left / per_row.max(1),
            });
        }
        left -= need;
    }
    let mut reader = Rows {
        bytes,
        pos,
        format: &format,
        path,
        ascii_tokens: None,
    };
    let mut cloud = PointCloud::default();
    let nv = elements[vertex_idx].count;
    let mut colors = Vec::with_capacity(if color_idx.is_some() { nv } else { 0 });
    let mut normals = Vec::with_capacity(if normal_idx.is_some() { nv } else { 0 });
    cloud.points.reserve(nv);
    let mut values = Vec::new();
    let mut list = Vec::new();
    let mut triangles = Vec::new();
    for (ei, el) in elements.iter().enumerate() {
        let faces = el.name == "face";
        for row in 0..el.count {
            values.clear();
            list.clear();
            reader.row(el, row, &mut values, &mut list)?;
            if faces {
                let bad = |v: f64| !(v >= 0.0 && v < nv as f64 && v.fract() == 0.0);
                if let Some(&v) = list.iter().find(|&&v| bad(v)) {
                    return Err(PlyError::BadValue {
                        path: path.to_owned(),
                        element: el.name.clone(),
                        row,
                        value: format!("vertex index {v} (the file has {nv} vertices)"),
                    });
                }
                for k in 2..list.len() {
                    triangles.push([list[0] as u32, list[k - 1] as u32, list[k] as u32]);
                }
                continue;
            }
            if ei != vertex_idx {
                continue;
            }
            cloud
                .points
                .push([values[ix] as f32, values[iy] as f32, values[iz] as f32]);
            if let Some(c) = color_idx {
                let conv = |v: f64| {
                    if color_is_float == Some(true) {
                        (v * 255.0).round().clamp(0.0, 255.0) as u8
                    } else {
                        v.clamp(0.0, 255.0) as u8
                    }
                };
                colors.push([conv(values[c[0]]), conv(values[c[1]]), conv(values[c[2]])]);
            }
            if let Some(n) = normal_idx {
                normals.push([values[n[0]] as f32, values[n[1]] as f32, values[n[2]] as f32]);
            }
        }
        if ei == vertex_idx && ei + 1 == elements.len() {
            break;
        }
    }
    if color_idx.is_some() {
        cloud.colors = Some(colors);
    }
    if normal_idx.is_some() {
        cloud.normals = Some(normals);
    }
    Ok((cloud, triangles))
}

struct Rows<'a> {
    bytes: &'a [u8],
    pos: usize,
    format: &'a Format,
    path: &'a Path,
    ascii_tokens: Option<std::str::SplitAsciiWhitespace<'a>>,
}

impl<'a> Rows<'a> {
    /// Reads one row; scalar property values are pushed to `out` in order
    /// (a list pushes NaN there, so indices match the property order), the
    /// items of every list to `list`.
    fn row(
        &mut self,
        el: &Element,
        row: usize,
        out: &mut Vec<f64>,
        list: &mut Vec<f64>,
    ) -> Result<(), PlyError> {
        let truncated = || PlyError::Truncated {
            path: self.path.to_owned(),
            element: el.name.clone(),
            row,
        };
        match self.format {
            Format::Binary { big } => {
                for p in &el.props {
                    match p {
                        Property::Scalar { ty, .. } => {
                            let end = self.pos + ty.size();
                            let b = self.bytes.get(self.pos..end).ok_or_else(truncated)?;
                            out.push(ty.read(b, *big));
                            self.pos = end;
                        }
                        Property::List { count, item } => {
                            let end = self.pos + count.size();
                            let b = self.bytes.get(self.pos..end).ok_or_else(truncated)?;
                            // A float count (`list float int`) may claim 1e30:
                            // the span is checked, never wrapped.
                            let n = count.read(b, *big).max(0.0) as usize;
                            let stop = n
                                .checked_mul(item.size())
                                .and_then(|len| end.checked_add(len))
                                .ok_or_else(truncated)?;
                            let items = self.bytes.get(end..stop).ok_or_else(truncated)?;
                            list.extend(items.chunks_exact(item.size()).map(|c| item.read(c, *big)));
                            self.pos = stop;
                            out.push(f64::NAN);
                        }
                    }
                }
            }
            Format::Ascii => {
                if self.ascii_tokens.is_none() {
                    let text =
                        std::str::from_utf8(&self.bytes[self.pos..]).map_err(|_| PlyError::BadValue {
                            path: self.path.to_owned(),
                            element: el.name.clone(),
                            row,
                            value: "<not utf-8>".into(),
                        })?;
                    self.ascii_tokens = Some(text.split_ascii_whitespace());
                }
                let toks = self.ascii_tokens.as_mut().ok_or_else(truncated)?;
                let next = |toks: &mut std::str::SplitAsciiWhitespace<'a>| -> Result<f64, PlyError> {
                    let t = toks.next().ok_or_else(truncated)?;
                    t.parse::<f64>().map_err(|_| PlyError::BadValue {
                        path: self.path.to_owned(),
                        element: el.name.clone(),
                        row,
                        value: t.to_owned(),
                    })
                };
                for p in &el.props {
                    match p {
                        Property::Scalar { .. } => out.push(next(toks)?),
                        Property::List { .. } => {
                            let n = next(toks)?.max(0.0) as usize;
                            for _ in 0..n {
                                list.push(next(toks)?);
                            }
                            out.push(f64::NAN);
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

/// Writes `cloud` as binary little-endian PLY (atomically: a temporary file
/// renamed into place, so a crash never leaves half a file behind).
pub fn write_ply(path: impl AsRef<Path>, cloud: &PointCloud) -> Result<(), PlyError> {
    write_ply_format(path, cloud, false)
}

/// Writes `cloud` as PLY, `ascii` or binary little-endian.
pub fn write_ply_format(path: impl AsRef<Path>, cloud: &PointCloud, ascii: bool) -> Result<(), PlyError> {
    let path = path.as_ref();
    let io = |source| {
        PlyError::Io(crate::IoError {
            path: path.to_owned(),
            source,
        })
    };
    let mut buf = Vec::with_capacity(cloud.len() * 27 + 256);
    let _ = write!(
        buf,
        "ply\nformat {} 1.0\ncomment written by matchpolicy\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\n",
        if ascii { "ascii" } else { "binary_little_endian" },
        cloud.len()
    );
    if cloud.normals.is_some() {
        let _ = write!(buf, "property float nx\nproperty float ny\nproperty float nz\n");
    }
    if cloud.colors.is_some() {
        let _ = write!(
            buf,
            "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        );
    }
    let _ = writeln!(buf, "end_header");
    for i in 0..cloud.len() {
        let p = cloud.points[i];
        let n = cloud.normals.as_ref().map(|n| n[i]);
        let c = cloud.colors.as_ref().map(|c| c[i]);
        if ascii {
            let _ = write!(buf, "{} {} {}", p[0], p[1], p[2]);
            if let Some(n) = n {
                let _ = write!(buf, " {} {} {}", n[0], n[1], n[2]);
            }
            if let Some(c) = c {
                let _ = write!(buf, " {} {} {}", c[0], c[1], c[2]);
            }
            buf.push(b'\n');
        } else {
            for v in p {
                buf.extend_from_slice(&v.to_le_bytes());
            }
            if let Some(n) = n {
                for v in n {
                    buf.extend_from_slice(&v.to_le_bytes());
                }
            }
            if let Some(c) = c {
                buf.extend_from_slice(&c);
            }
        }
    }
    let tmp = path.with_extension("ply.tmp");
    std::fs::write(&tmp, &buf).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> PointCloud {
        PointCloud {
            points: vec![[0.0, 1.0, 2.0], [-0.5, 0.25, 1e-3]],
            colors: Some(vec![[255, 0, 7], [1, 2, 3]]),
            normals: Some(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
        }
    }

    #[test]
    fn binary_and_ascii_round_trip() {
        let dir = std::env::temp_dir().join(format!("mp-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let round_trips = [false, true].map(|ascii| {
            let p = dir.join(format!("c{ascii}.ply"));
            write_ply_format(&p, &sample(), ascii).unwrap();
            read_ply(&p).unwrap()
        });
        let _ = std::fs::remove_dir_all(&dir);
        for back in round_trips {
            assert_eq!(back, sample());
        }
    }

    #[test]
    fn reads_foreign_layouts_and_skips_faces() {
        let text = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float intensity\nproperty float red\nproperty float green\nproperty float blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n1 2 3 0.5 1 0 0\n4 5 6 0.5 0 1 0\n3 0 1 1\n";
        let c = parse_ply(text, Path::new("x.ply")).unwrap();
        assert_eq!(c.points, vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        assert_eq!(c.colors, Some(vec![[255, 0, 0], [0, 255, 0]]));
        assert!(c.normals.is_none());
    }

    #[test]
    fn binary_faces_become_triangle_fans() {
        // A big-endian quad (one 4-gon face) and a little-endian triangle
        // with 16-bit indices: both list layouts, both byte orders.
        let mut quad = b"ply\nformat binary_big_endian 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n".to_vec();
        for p in [
            [0.0f32, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
        ] {
            for v in p {
                quad.extend(v.to_be_bytes());
            }
        }
        quad.push(4);
        for i in [0i32, 1, 2, 3] {
            quad.extend(i.to_be_bytes());
        }
        let (cloud, tris) = parse_ply_mesh(&quad, Path::new("quad.ply")).unwrap();
        assert_eq!(cloud.len(), 4);
        assert_eq!(tris, vec![[0, 1, 2], [0, 2, 3]]);

        let mut tri = b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar ushort vertex_index\nend_header\n".to_vec();
        for p in [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
            for v in p {
                tri.extend(v.to_le_bytes());
            }
        }
        tri.push(3);
        for i in [2u16, 1, 0] {
            tri.extend(i.to_le_bytes());
        }
        let (_, tris) = parse_ply_mesh(&tri, Path::new("tri.ply")).unwrap();
        assert_eq!(tris, vec![[2, 1, 0]]);
        // A face past the vertices is an error naming file and index.
        let n = tri.len();
        tri[n - 6..n - 4].copy_from_slice(&9u16.to_le_bytes());
        let e = parse_ply_mesh(&tri, Path::new("tri.ply"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("tri.ply") && e.contains("vertex index 9"), "{e}");
        // A float list count of 1e30 overflows the span: an error, not a
        // wrapped range.
        let mut huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list float int vertex_indices\nend_header\n".to_vec();
        huge.extend([0u8; 12]);
        huge.extend(1e30f32.to_le_bytes());
        huge.extend([0u8; 16]);
        assert!(parse_ply_mesh(&huge, Path::new("huge.ply")).is_err());
        // Cut inside the face list: truncated, not a panic.
        assert!(parse_ply_mesh(&tri[..n - 1], Path::new("tri.ply")).is_err());
    }

    /// Counts the file cannot hold are errors before anything is sized by
    /// them (fuzzing found a 115 TB allocation from a vertex count; an
    /// element with rows and no properties looped for ever).
    #[test]
    fn counts_beyond_the_file_are_errors_not_allocations() {
        let p = Path::new("big.ply");
        let huge = b"ply\nformat ascii 1.0\nelement vertex 9616985321045\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n";
        assert!(matches!(parse_ply(huge, p), Err(PlyError::Truncated { .. })));
        let binary = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0";
        assert!(matches!(parse_ply(binary, p), Err(PlyError::Truncated { .. })));
        let empty = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement nothing 1000000000000000000\nend_header\n0 0 0\n";
        let e = parse_ply(empty, p).unwrap_err().to_string();
        assert!(e.contains("no properties"), "{e}");
    }

    #[test]
    fn errors_name_the_file_and_cause() {
        let e = parse_ply(b"hello\n", Path::new("bad.ply")).unwrap_err();
        assert!(e.to_string().contains("bad.ply"));
        assert!(matches!(e, PlyError::NotPly { .. }));
        let trunc = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0";
        assert!(matches!(
            parse_ply(trunc, Path::new("t.ply")),
            Err(PlyError::Truncated { row: 0, .. })
        ));
        let nopos = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float a\nend_header\n1\n";
        assert!(matches!(
            parse_ply(nopos, Path::new("n.ply")),
            Err(PlyError::NoPositions { .. })
        ));
    }
}
