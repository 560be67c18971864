//! Feature statistics as LeRobot keeps them (per episode in the episodes
//! table, over the dataset in `meta/stats.json`): min, max, mean, std,
//! count and the quantiles its normalisers read.
//!
//! They are exact, not sampled: numbers are few (a handful per frame) and
//! kept whole; pixels are counted in one 256-bin histogram per channel,
//! which holds every quantile of a `u8` image exactly.

use serde_json::{Value, json};

/// The quantiles LeRobot 0.4+ writes, by name.
pub const QUANTILES: [(&str, f64); 5] = [
    ("q01", 0.01),
    ("q10", 0.10),
    ("q50", 0.50),
    ("q90", 0.90),
    ("q99", 0.99),
];

/// One statistic's values over a feature's dimensions.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// Frames counted.
    pub count: u64,
    /// In the order of [`QUANTILES`].
    pub quantiles: Vec<Vec<f64>>,
}

impl Summary {
    /// The JSON of `meta/stats.json`: flat lists for numbers (integers for
    /// an integer feature's min and max), `[C][1][1]` for images.
    pub fn to_json(&self, integer: bool, image: bool) -> Value {
        let shape = |v: &[f64], int: bool| -> Value {
            if image {
                Value::Array(v.iter().map(|x| json!([[x]])).collect())
            } else if int {
                Value::Array(v.iter().map(|x| json!(*x as i64)).collect())
            } else {
                json!(v)
            }
        };
        let mut m = serde_json::Map::new();
        m.insert("min".into(), shape(&self.min, integer));
        m.insert("max".into(), shape(&self.max, integer));
        m.insert("mean".into(), shape(&self.mean, false));
        m.insert("std".into(), shape(&self.std, false));
        m.insert("count".into(), json!([self.count]));
        for ((name, _), q) in QUANTILES.iter().zip(&self.quantiles) {
            m.insert((*name).into(), shape(q, false));
        }
        Value::Object(m)
    }
}

/// Every value of a numeric feature, per dimension.
#[derive(Clone, Debug, Default)]
pub struct Numbers {
    dims: Vec<Vec<f64>>,
}

impl Numbers {
    pub fn new(dims: usize) -> Self {
        Self {
            dims: vec![Vec::new(); dims],
        }
    }

    pub fn push(&mut self, row: &[f64]) {
        for (d, x) in self.dims.iter_mut().zip(row) {
            d.push(*x);
        }
    }

    pub fn extend(&mut self, other: &Numbers) {
        for (d, o) in self.dims.iter_mut().zip(&other.dims) {
            d.extend_from_slice(o);
        }
    }

    /// Population std (numpy's default, as LeRobot computes it) and
    /// linearly interpolated quantiles (numpy's default method).
    pub fn summary(&self) -> Summary {
        let count = self.dims.first().map_or(0, |d| d.len()) as u64;
        let mut s = Summary {
            min: Vec::new(),
            max: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
            count,
            quantiles: vec![Vec::new(); QUANTILES.len()],
        };
        for d in &self.dims {
            let mut v = d.clone();
            v.sort_by(f64::total_cmp);
            let n = v.len().max(1) as f64;
            let mean = v.iter().sum::<f64>() / n;
            let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            s.min.push(v.first().copied().unwrap_or(0.0));
            s.max.push(v.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for ((_, q), out) in QUANTILES.iter().zip(&mut s.quantiles) {
                out.push(quantile(&v, *q));
            }
        }
        s
    }
}

/// The `q` quantile of sorted `v`, interpolated between neighbours.
fn quantile(v: &[f64], q: f64) -> f64 {
    match v.len() {
        0 => 0.0,
        n => {
            let at = q * (n - 1) as f64;
            let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
            v[lo] + (v[hi] - v[lo]) * (at - lo as f64)
        }
    }
}

/// Pixels of an RGB feature: one histogram per channel, and the frames.
#[derive(Clone, Debug)]
pub struct Pixels {
    hist: [[u64; 256]; 3],
    frames: u64,
}

impl Default for Pixels {
    fn default() -> Self {
        Self {
            hist: [[0; 256]; 3],
            frames: 0,
        }
    }
}

impl Pixels {
    pub fn push(&mut self, rgb: &[[u8; 3]]) {
        for p in rgb {
            for (h, &v) in self.hist.iter_mut().zip(p) {
                h[v as usize] += 1;
            }
        }
        self.frames += 1;
    }

    pub fn extend(&mut self, other: &Pixels) {
        for c in 0..3 {
            for (a, b) in self.hist[c].iter_mut().zip(&other.hist[c]) {
                *a += b;
            }
        }
        self.frames += other.frames;
    }

    /// Per channel, in `[0, 1]` as LeRobot normalises images; `count` is
    /// frames, as LeRobot counts them.
    pub fn summary(&self) -> Summary {
        let mut s = Summary {
            min: Vec::new(),
            max: Vec::new(),
            mean: Vec::new(),
            std: Vec::new(),
            count: self.frames,
            quantiles: vec![Vec::new(); QUANTILES.len()],
        };
        for h in &self.hist {
            let n: u64 = h.iter().sum();
            let value = |i: usize| i as f64 / 255.0;
            let nf = n.max(1) as f64;
            let mean = h
                .iter()
                .enumerate()
                .map(|(i, &c)| value(i) * c as f64)
                .sum::<f64>()
                / nf;
            let var = h
                .iter()
                .enumerate()
                .map(|(i, &c)| (value(i) - mean).powi(2) * c as f64)
                .sum::<f64>()
                / nf;
            s.min.push(h.iter().position(|&c| c > 0).map_or(0.0, value));
            s.max.push(h.iter().rposition(|&c| c > 0).map_or(0.0, value));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for ((_, q), out) in QUANTILES.iter().zip(&mut s.quantiles) {
                out.push(hist_quantile(h, n, *q));
            }
        }
        s
    }
}

/// The `q` quantile of the values a histogram counts, interpolated as
/// [`quantile`] would on the sorted values.
fn hist_quantile(h: &[u64; 256], n: u64, q: f64) -> f64 {
    if n == 0 {
        return 0.0;
    }
    let at = q * (n - 1) as f64;
    let nth = |k: u64| -> f64 {
        let mut seen = 0;
        for (i, &c) in h.iter().enumerate() {
            seen += c;
            if seen > k {
                return i as f64 / 255.0;
            }
        }
        1.0
    };
    let (lo, hi) = (at.floor() as u64, at.ceil() as u64);
    let (a, b) = (nth(lo), nth(hi));
    a + (b - a) * (at - lo as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_match_numpys_definitions() {
        let mut n = Numbers::new(2);
        for k in 0..=10 {
            n.push(&[k as f64, 5.0]);
        }
        let s = n.summary();
        assert_eq!((s.min[0], s.max[0], s.mean[0], s.count), (0.0, 10.0, 5.0, 11));
        // np.std(range(11)) = sqrt(10); np.quantile(range(11), 0.01) = 0.1.
        assert!((s.std[0] - 10f64.sqrt()).abs() < 1e-12);
        assert!((s.quantiles[0][0] - 0.1).abs() < 1e-12);
        assert!((s.quantiles[2][0] - 5.0).abs() < 1e-12);
        assert_eq!((s.std[1], s.quantiles[4][1]), (0.0, 5.0));
    }

    #[test]
    fn a_histogram_gives_the_quantiles_of_the_pixels_themselves() {
        let pixels: Vec<[u8; 3]> = (0..=255u8).map(|v| [v, 255 - v, 7]).collect();
        let mut p = Pixels::default();
        p.push(&pixels);
        p.push(&pixels);
        let s = p.summary();
        let mut direct = Numbers::new(3);
        for px in pixels.iter().chain(&pixels) {
            direct.push(&px.map(|v| v as f64 / 255.0));
        }
        let d = direct.summary();
        assert_eq!(s.count, 2);
        for c in 0..3 {
            assert!((s.mean[c] - d.mean[c]).abs() < 1e-12);
            assert!((s.std[c] - d.std[c]).abs() < 1e-12);
            assert_eq!((s.min[c], s.max[c]), (d.min[c], d.max[c]));
            for q in 0..QUANTILES.len() {
                assert!((s.quantiles[q][c] - d.quantiles[q][c]).abs() < 1e-12, "q{q} c{c}");
            }
        }
        let j = s.to_json(false, true);
        assert_eq!(j["mean"].as_array().map(Vec::len), Some(3));
        assert!(j["q50"][0][0][0].is_number());
    }
}
