//! A grid for fixed-radius neighbour queries on camera-scale point
//! sets (the alignment's correspondences, the clusters of an object).

use std::collections::HashMap;

use nalgebra::Point3;

/// A multiply-xor hash for grid cells: SipHash's resistance to chosen keys
/// buys nothing here and costs most of a lookup.
#[derive(Default)]
struct CellHasher(u64);

impl std::hash::Hasher for CellHasher {
    fn finish(&self) -> u64 {
        // SplitMix64's finaliser: every output bit depends on every input.
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn write(&mut self, bytes: &[u8]) {
        for chunk in bytes.chunks(8) {
            let mut word = [0u8; 8];
            word[..chunk.len()].copy_from_slice(chunk);
            self.write_u64(u64::from_le_bytes(word));
        }
    }
    fn write_u64(&mut self, x: u64) {
        self.0 = (self.0 ^ x).wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(23);
    }
}

type Cells = HashMap<u64, Vec<u32>, std::hash::BuildHasherDefault<CellHasher>>;

/// A cell's three indices packed in one word, 21 bits each (a million
/// cells either way, kilometres at these sizes).
fn pack(k: [i64; 3]) -> u64 {
    k.iter()
        .fold(0u64, |acc, &x| (acc << 21) | (x as u64 & 0x1F_FFFF))
}

/// A cloud's points as the grid takes them.
pub fn points_of(c: &mp_library::PointCloud) -> Vec<Point3<f64>> {
    c.points
        .iter()
        .map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64))
        .collect()
}

/// A grid over points for fixed-radius neighbours: the cell is the
/// radius, so a point's neighbours are in its cell and the 26 around it.
pub struct Grid {
    cell: f64,
    cells: Layout,
}

/// Where a cell's points are listed.
enum Layout {
    /// Every cell of the points' bounding box in an array, each cell's
    /// points a run of `order`: a lookup is an index, not a hash (a cell
    /// outside the box is empty). The camera-scale sets the alignment asks about fit in
    /// a few million cells.
    Dense {
        low: [i64; 3],
        dims: [usize; 3],
        /// `starts[c]..starts[c + 1]` is cell `c`'s run.
        starts: Vec<u32>,
        /// Point indices, ascending within each run.
        order: Vec<u32>,
    },
    /// A hash map, for sets too wide for the array.
    Sparse(Cells),
}

/// The most cells a dense layout may have (about 16 MB of run starts).
const MAX_DENSE_CELLS: usize = 1 << 22;

/// Cell `k`'s place in a dense layout's array, `None` outside its box.
#[inline]
fn dense_index(low: &[i64; 3], dims: &[usize; 3], k: [i64; 3]) -> Option<usize> {
    let mut c = [0usize; 3];
    for a in 0..3 {
        match usize::try_from(k[a].wrapping_sub(low[a])) {
            Ok(v) if v < dims[a] => c[a] = v,
            _ => return None,
        }
    }
    Some((c[2] * dims[1] + c[1]) * dims[0] + c[0])
}

impl Grid {
    pub fn new(points: &[Point3<f64>], cell: f64) -> Self {
        Self::dense(points, cell).unwrap_or_else(|| Self::sparse(points, cell))
    }

    fn sparse(points: &[Point3<f64>], cell: f64) -> Self {
        let mut cells = Cells::default();
        for (i, p) in points.iter().enumerate() {
            // Camera-scale sets: a few million points at most.
            cells.entry(pack(Self::key(p, cell))).or_default().push(i as u32);
        }
        Self {
            cell,
            cells: Layout::Sparse(cells),
        }
    }

    /// `None` where the array would be too large (or there are no points,
    /// more than `u32` can count, or a point is not finite or so far out
    /// that its cell's neighbours cannot be numbered).
    fn dense(points: &[Point3<f64>], cell: f64) -> Option<Self> {
        if points.is_empty() || points.len() >= u32::MAX as usize {
            return None;
        }
        const FAR: i64 = 1 << 40;
        let keys: Vec<[i64; 3]> = points.iter().map(|p| Self::key(p, cell)).collect();
        let mut low = [i64::MAX; 3];
        let mut high = [i64::MIN; 3];
        for (k, p) in keys.iter().zip(points) {
            if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) || k.iter().any(|v| v.abs() > FAR) {
                return None;
            }
            for a in 0..3 {
                low[a] = low[a].min(k[a]);
                high[a] = high[a].max(k[a]);
            }
        }
        let mut dims = [0usize; 3];
        let mut total = 1usize;
        for a in 0..3 {
            dims[a] = usize::try_from(high[a].checked_sub(low[a])?.checked_add(1)?).ok()?;
            total = total.checked_mul(dims[a])?;
        }
        if total > MAX_DENSE_CELLS {
            return None;
        }
        let cells: Vec<usize> = keys
            .iter()
            .map(|k| dense_index(&low, &dims, *k))
            .collect::<Option<_>>()?;
        // A counting sort by cell, stable: each run lists its points in
        // ascending order, as the hash map's pushes did.
        let mut starts = vec![0u32; total + 1];
        for &c in &cells {
            starts[c + 1] += 1;
        }
        for c in 0..total {
            starts[c + 1] += starts[c];
        }
        let mut next = starts.clone();
        let mut order = vec![0u32; points.len()];
        for (i, &c) in cells.iter().enumerate() {
            order[next[c] as usize] = i as u32;
            next[c] += 1;
        }
        Some(Self {
            cell,
            cells: Layout::Dense {
                low,
                dims,
                starts,
                order,
            },
        })
    }

    fn key(p: &Point3<f64>, cell: f64) -> [i64; 3] {
        [p.x, p.y, p.z].map(|x| (x / cell).floor() as i64)
    }

    /// The indices of the points in cell `k`, in ascending order.
    #[inline]
    fn run(&self, k: [i64; 3]) -> &[u32] {
        match &self.cells {
            Layout::Dense {
                low,
                dims,
                starts,
                order,
            } => match dense_index(low, dims, k) {
                Some(f) => &order[starts[f] as usize..starts[f + 1] as usize],
                None => &[],
            },
            Layout::Sparse(cells) => cells.get(&pack(k)).map_or(&[], |v| v.as_slice()),
        }
    }

    /// The nearest of `points` (the ones the grid was built on) within the
    /// radius of `p`.
    pub fn nearest(&self, points: &[Point3<f64>], p: &Point3<f64>) -> Option<usize> {
        let k = Self::key(p, self.cell);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    for &j in self.run([
                        k[0].wrapping_add(dx),
                        k[1].wrapping_add(dy),
                        k[2].wrapping_add(dz),
                    ]) {
                        let j = j as usize;
                        let d = (points[j] - p).norm_squared();
                        if best.is_none_or(|(b, _)| d < b) {
                            best = Some((d, j));
                        }
                    }
                }
            }
        }
        best.filter(|(d, _)| *d <= self.cell * self.cell).map(|(_, j)| j)
    }

    /// Every one of `points` within the radius of `p`, in no set order.
    pub fn within<'a>(
        &'a self,
        points: &'a [Point3<f64>],
        p: &'a Point3<f64>,
    ) -> impl Iterator<Item = usize> + 'a {
        let k = Self::key(p, self.cell);
        let r2 = self.cell * self.cell;
        (0..27)
            .flat_map(move |n: i64| {
                self.run([
                    k[0].wrapping_add(n / 9 - 1),
                    k[1].wrapping_add((n / 3) % 3 - 1),
                    k[2].wrapping_add(n % 3 - 1),
                ])
            })
            .map(|&j| j as usize)
            .filter(move |&j| (points[j] - p).norm_squared() <= r2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The array and the hash map give the same answers, nearest and
    /// within, for queries on, near and far from a curved sheet (ties to
    /// the lower index: exact duplicates included).
    #[test]
    fn the_dense_layout_answers_as_the_hash_map_does() {
        let mut points: Vec<Point3<f64>> = (0..4000)
            .map(|i| {
                let (u, v) = ((i % 80) as f64 * 0.004, (i / 80) as f64 * 0.004);
                Point3::new(
                    u,
                    v,
                    0.03 * (15.0 * u).sin() + 0.001 * ((i * 7919) % 13) as f64 / 13.0,
                )
            })
            .collect();
        points.push(points[17]);
        for cell in [0.006, 0.012] {
            let dense = Grid::dense(&points, cell).expect("small enough for the array");
            let sparse = Grid::sparse(&points, cell);
            let (mut hits, mut misses) = (0, 0);
            for i in 0..3000 {
                let q = Point3::new(
                    (i % 61) as f64 * 0.0055 - 0.01,
                    (i / 61) as f64 * 0.0045 - 0.01,
                    ((i * 31) % 17) as f64 * 0.004 - 0.03,
                );
                let a = dense.nearest(&points, &q);
                assert_eq!(a, sparse.nearest(&points, &q), "{q:?} at {cell}");
                if a.is_some() {
                    hits += 1;
                } else {
                    misses += 1;
                }
                let w: Vec<usize> = dense.within(&points, &q).collect();
                let v: Vec<usize> = sparse.within(&points, &q).collect();
                assert_eq!(w, v, "{q:?} at {cell}");
            }
            assert!(
                hits > 300 && misses > 300,
                "both kinds of query: {hits} hits, {misses} misses"
            );
            assert_eq!(dense.nearest(&points, &points[4000]), Some(17));
        }
        // A set too wide for the array, or with a point at infinity, falls
        // back to the map; queries at infinity find nothing.
        let wide = [Point3::new(0.0, 0.0, 0.0), Point3::new(1e4, 1e4, 1e4)];
        assert!(Grid::dense(&wide, 0.01).is_none());
        assert_eq!(
            Grid::new(&wide, 0.01).nearest(&wide, &Point3::new(1e4, 1e4, 1e4)),
            Some(1)
        );
        let odd = [Point3::new(0.0, 0.0, 0.0), Point3::new(f64::INFINITY, 0.0, 0.0)];
        assert!(Grid::dense(&odd, 0.01).is_none());
        assert_eq!(
            Grid::new(&odd, 0.01).nearest(&odd, &Point3::new(0.001, 0.0, 0.0)),
            Some(0)
        );
        let grid = Grid::new(&points, 0.01);
        assert_eq!(
            grid.nearest(&points, &Point3::new(f64::INFINITY, 0.0, f64::NAN)),
            None
        );
        assert_eq!(
            grid.within(&points, &Point3::new(f64::NEG_INFINITY, 0.0, 0.0))
                .count(),
            0
        );
    }
}
