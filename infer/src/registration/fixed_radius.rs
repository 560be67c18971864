//! "The nearest point within r": the query ICP and every fitness
//! evaluation ask hundreds of thousands of times per registration, always
//! with one of a few radii per cloud.
//!
//! A k-d tree answers it by descending and then proving the candidate
//! nearest, visiting two to four 32-point leaves one point at a time
//! (200-450 ns here). With the radius known in advance the search can be
//! done once, at build time: space is cut into cubes of side 2r and each
//! cube lists every point within r of it (a point lands in at most 2×2×2
//! cubes). A query then reads one list, one contiguous run of points
//! padded to whole vector lanes, with no branch to mispredict.
//!
//! Answers are exact and ties go to the lower index, so results do not
//! depend on the layout, on which thread built a grid, or on whether a grid
//! was used at all.

use std::ops::Range;

/// The points' least and greatest coordinate along each axis.
pub(super) fn bounding_box(points: &[[f32; 3]]) -> ([f32; 3], [f32; 3]) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// Lanes of the distance scan: two SSE registers or one AVX register.
const LANES: usize = 8;

/// Relative slack on the radius, so that float rounding never hides a
/// point a caller's own distance test would accept.
const SLACK: f32 = 1e-5;

pub struct FixedRadiusGrid {
    radius: f32,
    origin: [f32; 3],
    inv_cell: f32,
    cells: Cells,
    entries: Entries,
}

/// Every cell's run, one after another: coordinates apart (so that a scan
/// loads whole lanes) and each point's index, padded to whole lanes with
/// points at infinity (which never win) and index `u32::MAX`.
struct Entries {
    x: Vec<f32>,
    y: Vec<f32>,
    z: Vec<f32>,
    index: Vec<u32>,
}

impl Entries {
    fn padding(len: usize) -> Self {
        Self {
            x: vec![f32::INFINITY; len],
            y: vec![f32::INFINITY; len],
            z: vec![f32::INFINITY; len],
            index: vec![u32::MAX; len],
        }
    }
}

/// Where a cell's run is found.
enum Cells {
    /// One slot per cell of the points' bounding box, `(first entry,
    /// entries)`: a lookup is an index (the hash probe was a tenth of ICP's
    /// time). For every box up to `DENSE_PER_ENTRY` slots per entry.
    Dense {
        dims: [usize; 3],
        limit: [f32; 3],
        runs: Vec<(u32, u32)>,
    },
    /// Open-addressing table: cell key → (first entry, entries), `EMPTY`
    /// marks a free slot. For clouds wide against the radius.
    Hashed {
        keys: Vec<u64>,
        runs: Vec<(u32, u32)>,
        shift: u32,
    },
}

/// The dense layout's memory bound: at most this many slots (8 bytes) per
/// (cell, point) entry, which itself takes 16.
const DENSE_PER_ENTRY: usize = 4;

const EMPTY: u64 = u64::MAX;

/// Cells per axis at most, so that a key packs three coordinates.
const AXIS_CELLS: f32 = (1u32 << 21) as f32;

#[inline]
fn slot(key: u64, shift: u32) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> shift) as usize
}

impl FixedRadiusGrid {
    /// `None` for an empty cloud, a radius that is not positive and finite,
    /// or a cloud so wide against the radius that cells cannot be numbered
    /// (callers then use the tree).
    pub fn new(points: &[[f32; 3]], radius: f32) -> Option<Self> {
        if points.is_empty() || !(radius > 0.0 && radius.is_finite()) {
            return None;
        }
        let r = radius * (1.0 + SLACK);
        let cell = 2.0 * r;
        let (lo, hi) = bounding_box(points);
        // One spare cell below the lowest point, so that every cell a point
        // reaches into has a non-negative coordinate.
        let origin = [lo[0] - cell, lo[1] - cell, lo[2] - cell];
        if (0..3).any(|a| (hi[a] - origin[a]) / cell + 2.0 >= AXIS_CELLS) {
            return None;
        }
        let inv_cell = 1.0 / cell;
        let coord = |v: f32, a: usize| ((v - origin[a]) * inv_cell) as u64;

        // The cells of side 2r that each point lies within r of.
        let span = |p: &[f32; 3], a: usize| coord(p[a] - r, a)..=coord(p[a] + r, a);
        let spans = |p: &[f32; 3]| [span(p, 0), span(p, 1), span(p, 2)];
        let entries: usize = points
            .iter()
            .map(|p| {
                spans(p)
                    .iter()
                    .map(|s| (s.end() - s.start() + 1) as usize)
                    .product::<usize>()
            })
            .sum();
        // The highest cell any point reaches, per axis (coordinates are
        // monotone in the point's).
        let dims = [0, 1, 2].map(|a| coord(hi[a] + r, a) as usize + 1);
        let volume = dims.iter().try_fold(1usize, |v, &d| v.checked_mul(d));
        let (cells, entries) = match volume {
            Some(v) if v <= DENSE_PER_ENTRY * entries => dense(points, dims, v, spans),
            _ => hashed(points, entries, spans),
        };
        Some(Self {
            radius,
            origin,
            inv_cell,
            cells,
            entries,
        })
    }

    /// The radius the grid answers for.
    pub fn radius(&self) -> f32 {
        self.radius
    }

    /// The nearest point within the grid's radius (index, squared
    /// distance), ties to the lower index. A point up to a few ulps beyond
    /// the radius may be returned: callers apply their own threshold.
    #[inline]
    pub fn nearest(&self, q: &[f32; 3]) -> Option<(usize, f32)> {
        let run = self.run_of(q)?;
        let r = self.radius * (1.0 + SLACK);
        self.scan(q, run, r * r)
    }

    /// The run of entries that a query at `q` scans.
    #[inline]
    fn run_of(&self, q: &[f32; 3]) -> Option<Range<usize>> {
        let limit = match &self.cells {
            Cells::Dense { limit, .. } => *limit,
            Cells::Hashed { .. } => [AXIS_CELLS; 3],
        };
        let mut c = [0usize; 3];
        for a in 0..3 {
            let v = (q[a] - self.origin[a]) * self.inv_cell;
            // Also false for NaN: no answer rather than a wrong one.
            if !(0.0..limit[a]).contains(&v) {
                return None;
            }
            // Below 2^21: the 32-bit conversion is one instruction.
            c[a] = v as i32 as usize;
        }
        let (first, len) = match &self.cells {
            Cells::Dense { dims, runs, .. } => runs[(c[2] * dims[1] + c[1]) * dims[0] + c[0]],
            Cells::Hashed { keys, runs, shift } => {
                let key = ((c[2] as u64) << 42) | ((c[1] as u64) << 21) | c[0] as u64;
                let mut s = slot(key, *shift);
                loop {
                    match keys[s] {
                        k if k == key => break runs[s],
                        EMPTY => return None,
                        _ => s = (s + 1) & (keys.len() - 1),
                    }
                }
            }
        };
        (len > 0).then(|| first as usize..(first + len) as usize)
    }

    /// Nearest of the run `run` (a whole number of lanes), kept per lane
    /// so that the loop is a vector compare-and-select, then reduced
    /// across lanes. Where the CPU has AVX2 the same loop runs eight lanes
    /// per instruction (the x86_64 baseline gives four): the arithmetic is
    /// the same, without fused multiply-adds, so the answer is the same bits.
    #[inline]
    fn scan(&self, q: &[f32; 3], run: Range<usize>, max_d2: f32) -> Option<(usize, f32)> {
        // Lanes keep a point strictly nearer than their best so far; from
        // the next float up, a point at exactly `max_d2` counts too.
        let bound = max_d2.next_up();
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: AVX2 was just detected.
            return unsafe { self.scan_avx2(q, run, bound) };
        }
        self.scan_lanes(q, run, bound)
    }

    /// [`FixedRadiusGrid::scan_lanes`] in AVX2 registers, written out: the
    /// compiler split the generic form's mixed float and integer lanes into
    /// shuffles that cost as much as the arithmetic.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn scan_avx2(&self, q: &[f32; 3], run: Range<usize>, bound: f32) -> Option<(usize, f32)> {
        use std::arch::x86_64::*;
        let start = run.start;
        let e = &self.entries;
        let (x, y, z) = (&e.x[run.clone()], &e.y[run.clone()], &e.z[run]);
        let (qx, qy, qz) = (_mm256_set1_ps(q[0]), _mm256_set1_ps(q[1]), _mm256_set1_ps(q[2]));
        let mut best = _mm256_set1_ps(bound);
        let mut best_k = _mm256_set1_epi32(-1);
        let mut k = _mm256_setzero_si256();
        let one = _mm256_set1_epi32(1);
        let lanes = x
            .chunks_exact(LANES)
            .zip(y.chunks_exact(LANES))
            .zip(z.chunks_exact(LANES));
        for ((xc, yc), zc) in lanes {
            // SAFETY: each chunk holds `LANES` (8) f32.
            let (vx, vy, vz) = unsafe {
                (
                    _mm256_loadu_ps(xc.as_ptr()),
                    _mm256_loadu_ps(yc.as_ptr()),
                    _mm256_loadu_ps(zc.as_ptr()),
                )
            };
            let (dx, dy, dz) = (
                _mm256_sub_ps(vx, qx),
                _mm256_sub_ps(vy, qy),
                _mm256_sub_ps(vz, qz),
            );
            let d2 = _mm256_add_ps(
                _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)),
                _mm256_mul_ps(dz, dz),
            );
            let take = _mm256_cmp_ps::<_CMP_LT_OQ>(d2, best);
            best = _mm256_blendv_ps(best, d2, take);
            best_k = _mm256_blendv_epi8(best_k, k, _mm256_castps_si256(take));
            k = _mm256_add_epi32(k, one);
        }
        let (mut d2, mut kk) = ([0.0f32; LANES], [0u32; LANES]);
        // SAFETY: both arrays hold eight 32-bit lanes.
        unsafe {
            _mm256_storeu_ps(d2.as_mut_ptr(), best);
            _mm256_storeu_si256(kk.as_mut_ptr().cast(), best_k);
        }
        self.merge(start, &d2, &kk, bound)
    }

    #[inline(always)]
    fn scan_lanes(&self, q: &[f32; 3], run: Range<usize>, bound: f32) -> Option<(usize, f32)> {
        let start = run.start;
        let e = &self.entries;
        let (x, y, z) = (&e.x[run.clone()], &e.y[run.clone()], &e.z[run]);
        let mut best_d2 = [bound; LANES];
        let mut best_k = [u32::MAX; LANES];
        let lanes = x
            .chunks_exact(LANES)
            .zip(y.chunks_exact(LANES))
            .zip(z.chunks_exact(LANES));
        for (k, ((xc, yc), zc)) in lanes.enumerate() {
            for l in 0..LANES {
                let (dx, dy, dz) = (xc[l] - q[0], yc[l] - q[1], zc[l] - q[2]);
                let d2 = dx * dx + dy * dy + dz * dz;
                let take = d2 < best_d2[l];
                best_d2[l] = if take { d2 } else { best_d2[l] };
                best_k[l] = if take { k as u32 } else { best_k[l] };
            }
        }
        self.merge(start, &best_d2, &best_k, bound)
    }

    /// The lanes' minima merged: the least distance, then the lowest index
    /// among the lanes that hold it (usually one). A run lists its points
    /// by ascending index, so within a lane the first of equal distances,
    /// which a strict `<` keeps, is the lower index: the indices need not
    /// be read until here.
    #[inline(always)]
    fn merge(
        &self,
        start: usize,
        best_d2: &[f32; LANES],
        best_k: &[u32; LANES],
        bound: f32,
    ) -> Option<(usize, f32)> {
        let d2 = best_d2.iter().copied().fold(bound, f32::min);
        if d2 >= bound {
            return None;
        }
        let mut holders = (0..LANES).fold(0u32, |m, l| m | (((best_d2[l] == d2) as u32) << l));
        let mut i = u32::MAX;
        while holders != 0 {
            let l = holders.trailing_zeros() as usize;
            holders &= holders - 1;
            i = i.min(self.entries.index[start + best_k[l] as usize * LANES + l]);
        }
        Some((i as usize, d2))
    }
}

/// The cells of side 2r that a point lies within r of, per axis.
type Spans = [std::ops::RangeInclusive<u64>; 3];

/// The dense layout: a counting sort over the box's `volume` cells, so
/// that points enter each cell's run in ascending index, as the hashed
/// layout's sort puts them.
fn dense(
    points: &[[f32; 3]],
    dims: [usize; 3],
    volume: usize,
    spans: impl Fn(&[f32; 3]) -> Spans,
) -> (Cells, Entries) {
    let at = |c: [u64; 3]| (c[2] as usize * dims[1] + c[1] as usize) * dims[0] + c[0] as usize;
    let each_cell = |p: &[f32; 3], f: &mut dyn FnMut(usize)| {
        let [sx, sy, sz] = spans(p);
        for cz in sz {
            for cy in sy.clone() {
                for cx in sx.clone() {
                    f(at([cx, cy, cz]));
                }
            }
        }
    };
    let mut count = vec![0u32; volume];
    for p in points {
        each_cell(p, &mut |c| count[c] += 1);
    }
    let mut runs = vec![(0u32, 0u32); volume];
    let mut total = 0u32;
    for (run, &n) in runs.iter_mut().zip(&count) {
        if n > 0 {
            let padded = n.div_ceil(LANES as u32) * LANES as u32;
            *run = (total, padded);
            total += padded;
        }
    }
    let mut e = Entries::padding(total as usize);
    let mut cursor: Vec<u32> = runs.iter().map(|r| r.0).collect();
    for (i, p) in points.iter().enumerate() {
        each_cell(p, &mut |c| {
            let k = cursor[c] as usize;
            cursor[c] += 1;
            (e.x[k], e.y[k], e.z[k], e.index[k]) = (p[0], p[1], p[2], i as u32);
        });
    }
    let limit = dims.map(|d| d as f32);
    (Cells::Dense { dims, limit, runs }, e)
}

/// The hashed layout: every (cell, point) pair sorted, runs in key order.
fn hashed(points: &[[f32; 3]], entries: usize, spans: impl Fn(&[f32; 3]) -> Spans) -> (Cells, Entries) {
    let key = |c: [u64; 3]| (c[2] << 42) | (c[1] << 21) | c[0];
    let mut pairs: Vec<(u64, u32)> = Vec::with_capacity(entries);
    for (i, p) in points.iter().enumerate() {
        let [sx, sy, sz] = spans(p);
        for cz in sz {
            for cy in sy.clone() {
                for cx in sx.clone() {
                    pairs.push((key([cx, cy, cz]), i as u32));
                }
            }
        }
    }
    pairs.sort_unstable();
    let cells = pairs.chunk_by(|a, b| a.0 == b.0).count();
    let bits = (2 * cells).next_power_of_two().trailing_zeros().max(4);
    let shift = 64 - bits;
    let mut keys = vec![EMPTY; 1 << bits];
    let mut runs = vec![(0u32, 0u32); 1 << bits];
    let padded = pairs.len() + cells * (LANES - 1);
    let mut e = Entries {
        x: Vec::with_capacity(padded),
        y: Vec::with_capacity(padded),
        z: Vec::with_capacity(padded),
        index: Vec::with_capacity(padded),
    };
    for run in pairs.chunk_by(|a, b| a.0 == b.0) {
        let first = e.x.len() as u32;
        for &(_, i) in run {
            let p = points[i as usize];
            e.x.push(p[0]);
            e.y.push(p[1]);
            e.z.push(p[2]);
            e.index.push(i);
        }
        // Pad to whole lanes.
        while !e.x.len().is_multiple_of(LANES) {
            e.x.push(f32::INFINITY);
            e.y.push(f32::INFINITY);
            e.z.push(f32::INFINITY);
            e.index.push(u32::MAX);
        }
        let mut s = slot(run[0].0, shift);
        while keys[s] != EMPTY {
            s = (s + 1) & (keys.len() - 1);
        }
        keys[s] = run[0].0;
        runs[s] = (first, e.x.len() as u32 - first);
    }
    (Cells::Hashed { keys, runs, shift }, e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::neighbors::KdTree;
    use crate::registration::rigid::SplitMix64;

    /// The definition, by brute force: the least squared distance (the
    /// scan's arithmetic) at most the slackened radius squared, ties to
    /// the lowest index.
    fn nearest_by_definition(pts: &[[f32; 3]], q: &[f32; 3], radius: f32) -> Option<(usize, f32)> {
        let r = radius * (1.0 + SLACK);
        let max2 = r * r;
        let mut best: Option<(usize, f32)> = None;
        for (i, p) in pts.iter().enumerate() {
            let (dx, dy, dz) = (p[0] - q[0], p[1] - q[1], p[2] - q[2]);
            let d2 = dx * dx + dy * dy + dz * dz;
            if d2 <= max2 && best.is_none_or(|b| d2 < b.1) {
                best = Some((i, d2));
            }
        }
        best
    }

    #[test]
    fn ties_go_to_the_lowest_index_in_both_layouts() {
        // A lattice (many equal distances) with every fifth point repeated
        // at a later index, so that equal points sit in different lanes.
        let mut pts: Vec<[f32; 3]> = Vec::new();
        for i in 0..12 {
            for j in 0..12 {
                pts.push([i as f32 * 0.004, j as f32 * 0.004, ((i + j) % 3) as f32 * 0.002]);
            }
        }
        let n = pts.len();
        for k in (0..n).step_by(5) {
            pts.push(pts[k]);
        }
        // The same cloud a kilometre from a copy of its first row: too
        // sparse a box for the dense layout.
        let mut far = pts.clone();
        far.extend(pts[..12].iter().map(|p| [p[0] + 1000.0, p[1], p[2]]));
        let mut layouts = Vec::new();
        for cloud in [&pts, &far] {
            for radius in [0.002f32, 0.004, 0.0085] {
                let grid = FixedRadiusGrid::new(cloud, radius).expect("grid");
                layouts.push(matches!(grid.cells, Cells::Dense { .. }));
                for (k, p) in cloud.iter().enumerate() {
                    // On a point, midway between lattice points, and at
                    // exactly one spacing from one (a distance at the radius).
                    for q in [*p, [p[0] + 0.002, p[1], p[2]], [p[0] + 0.002, p[1] + 0.002, p[2]]] {
                        assert_eq!(
                            grid.nearest(&q),
                            nearest_by_definition(cloud, &q, radius),
                            "point {k}, query {q:?}, radius {radius}"
                        );
                    }
                }
            }
        }
        assert_eq!(layouts, [true, true, true, false, false, false]);
    }

    #[test]
    fn answers_exactly_what_the_tree_answers() {
        // A noisy curved sheet, queried near it and far from it, at radii
        // below and above the point spacing.
        let mut rng = SplitMix64::for_item(7, 0);
        let mut uniform = move || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        let mut pts = Vec::new();
        for _ in 0..3000 {
            let (u, v) = (uniform() * 0.2, uniform() * 0.1);
            pts.push([u, v, 0.05 * (20.0 * u).sin() + 0.002 * uniform()]);
        }
        // Exact duplicates: ties must go to the lower index.
        pts.push(pts[10]);
        pts.push(pts[20]);
        let tree = KdTree::new(&pts);
        let (mut hits, mut misses) = (0, 0);
        let mut layouts = Vec::new();
        for radius in [0.002f32, 0.006, 0.02] {
            let grid = FixedRadiusGrid::new(&pts, radius).expect("grid");
            layouts.push(matches!(grid.cells, Cells::Dense { .. }));
            for _ in 0..3000 {
                let q = [
                    uniform() * 0.24 - 0.02,
                    uniform() * 0.14 - 0.02,
                    uniform() * 0.14 - 0.07,
                ];
                let (j, d2) = tree.nearest(&q).expect("tree");
                match grid.nearest(&q) {
                    Some((g, gd2)) if d2 <= radius * radius => {
                        hits += 1;
                        assert_eq!(gd2, d2);
                        assert!(g == j || pts[g] == pts[j], "{g} vs {j}");
                    }
                    Some((_, gd2)) => assert!(gd2 > radius * radius * 0.9999, "beyond r: {gd2}"),
                    None => {
                        misses += 1;
                        assert!(d2 > radius * radius, "missed a point at {} < {radius}", d2.sqrt());
                    }
                }
            }
            let g = FixedRadiusGrid::new(&pts, radius).expect("grid");
            assert_eq!(g.nearest(&pts[3000]), Some((10, 0.0)));
            assert_eq!(g.nearest(&pts[3001]), Some((20, 0.0)));
        }
        assert_eq!(layouts, [true; 3]);
        // Two clusters a kilometre apart: too sparse a box for the dense
        // layout, answered through the hash table the same way.
        let far: Vec<[f32; 3]> = pts[..500]
            .iter()
            .chain(&pts[500..1000])
            .enumerate()
            .map(|(i, p)| if i < 500 { *p } else { [p[0] + 1000.0, p[1], p[2]] })
            .collect();
        let (tree, grid) = (
            KdTree::new(&far),
            FixedRadiusGrid::new(&far, 0.006).expect("grid"),
        );
        assert!(matches!(grid.cells, Cells::Hashed { .. }));
        for (k, p) in far.iter().enumerate().step_by(5) {
            let q = [p[0] + 0.001, p[1] - 0.002, p[2]];
            let (j, d2) = tree.nearest(&q).expect("tree");
            assert_eq!(
                grid.nearest(&q).map(|g| (far[g.0], g.1)),
                Some((far[j], d2)),
                "query {k}"
            );
        }
        assert!(
            hits > 1000 && misses > 1000,
            "the test must see both: {hits} hits, {misses} misses"
        );
        let grid = FixedRadiusGrid::new(&pts, 0.01).expect("grid");
        // The portable lanes give what the CPU's vector form gave above.
        let mut scanned = 0;
        for p in pts.iter().step_by(7) {
            let q = [p[0] + 0.003, p[1] - 0.002, p[2] + 0.001];
            if let Some(run) = grid.run_of(&q) {
                scanned += 1;
                let max2 = 0.01f32 * 0.01;
                assert_eq!(
                    grid.scan_lanes(&q, run.clone(), max2.next_up()),
                    grid.scan(&q, run, max2)
                );
            }
        }
        assert!(scanned > 300, "{scanned}");
        assert!(grid.nearest(&[f32::NAN, 0.0, 0.0]).is_none());
        assert!(grid.nearest(&[5.0, 5.0, 5.0]).is_none());
        assert!(FixedRadiusGrid::new(&[], 0.01).is_none());
        assert!(FixedRadiusGrid::new(&pts, 0.0).is_none());
        assert!(FixedRadiusGrid::new(&pts, f32::NAN).is_none());
    }
}
