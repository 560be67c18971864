//! A hash grid for fixed-radius neighbour queries on camera-scale point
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

type Cells = HashMap<u64, Vec<usize>, std::hash::BuildHasherDefault<CellHasher>>;

/// A cell's three indices packed in one word, 21 bits each (a million
/// cells either way, kilometres at these sizes).
fn pack(k: [i64; 3]) -> u64 {
    k.iter()
        .fold(0u64, |acc, &x| (acc << 21) | (x as u64 & 0x1F_FFFF))
}

/// A hash grid over points for fixed-radius neighbours: the cell is the
/// radius, so a point's neighbours are in its cell and the 26 around it.
pub struct Grid {
    cell: f64,
    cells: Cells,
}

impl Grid {
    pub fn new(points: &[Point3<f64>], cell: f64) -> Self {
        let mut cells = Cells::default();
        for (i, p) in points.iter().enumerate() {
            cells.entry(pack(Self::key(p, cell))).or_default().push(i);
        }
        Self { cell, cells }
    }

    fn key(p: &Point3<f64>, cell: f64) -> [i64; 3] {
        [p.x, p.y, p.z].map(|x| (x / cell).floor() as i64)
    }

    /// The nearest of `points` (the ones the grid was built on) within the
    /// radius of `p`.
    pub fn nearest(&self, points: &[Point3<f64>], p: &Point3<f64>) -> Option<usize> {
        let k = Self::key(p, self.cell);
        let mut best: Option<(f64, usize)> = None;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(c) = self.cells.get(&pack([k[0] + dx, k[1] + dy, k[2] + dz])) else {
                        continue;
                    };
                    for &j in c {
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
                let cell = pack([k[0] + n / 9 - 1, k[1] + (n / 3) % 3 - 1, k[2] + n % 3 - 1]);
                self.cells.get(&cell).into_iter().flatten().copied()
            })
            .filter(move |&j| (points[j] - p).norm_squared() <= r2)
    }
}
