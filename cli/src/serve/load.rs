//! A load generator for [`super::serve`]: recorded sessions' step requests
//! sent by `c` clients at once, each on its own connection, back to back;
//! latency percentiles and throughput per concurrency. With `faults`, a
//! share of the requests is replaced by a fault (malformed msgpack, a
//! wrong shape, a NaN, an oversized message, a client that hangs up
//! mid-request), for a soak test.

use std::time::{Duration, Instant};

use super::Client;
use super::msgpack::{self, NdArray, Value};

/// One concurrency's outcome.
#[derive(Clone, Debug, Default)]
pub struct Run {
    pub clients: usize,
    pub served: usize,
    pub refused: usize,
    pub failed: usize,
    /// Seconds per answered request, sorted.
    pub latencies: Vec<f64>,
    pub wall: f64,
    /// Faults sent, by kind, and how many got the error reply they should.
    pub faults: Vec<(&'static str, usize, usize)>,
}

impl Run {
    pub fn percentile(&self, p: f64) -> f64 {
        if self.latencies.is_empty() {
            return f64::NAN;
        }
        let k = ((self.latencies.len() - 1) as f64 * p).round() as usize;
        self.latencies[k.min(self.latencies.len() - 1)]
    }

    pub fn rps(&self) -> f64 {
        self.served as f64 / self.wall.max(1e-9)
    }
}

const FAULTS: [&str; 5] = ["malformed", "shape", "nan", "oversized", "hang-up"];

fn fault(kind: &str, url: &str, valid: &Value) -> bool {
    let pts = |n: usize, w: usize, v: f32| NdArray::from_f32(vec![n, w], &vec![v; n * w]).to_value();
    let req = |o: Value| {
        Value::Map(vec![
            (
                Value::str("task"),
                valid.get("task").cloned().unwrap_or(Value::Nil),
            ),
            (Value::str("object_points"), o),
            (Value::str("placement_points"), pts(8, 3, 0.0)),
        ])
    };
    let Ok(mut c) = Client::connect(url) else {
        return false;
    };
    match kind {
        "malformed" => c
            .send_raw(vec![0xc1, 0x00])
            .is_err_and(|e| e.contains("malformed")),
        "shape" => c.infer(&req(pts(8, 2, 0.0))).is_err_and(|e| e.contains("shape")),
        "nan" => c
            .infer(&req(pts(8, 3, f32::NAN)))
            .is_err_and(|e| e.contains("non-finite")),
        "oversized" => c.send_raw(vec![0u8; 80 << 20]).is_err(),
        // A request's first bytes, then gone: nothing to check but that
        // the server goes on.
        _ => {
            let b = msgpack::to_bytes(valid);
            drop(c.send_partial(&b[..b.len() / 2]));
            true
        }
    }
}

/// `requests` requests (round robin over `pool`) from `clients` clients;
/// every `fault_every`-th one a fault instead, where set.
pub fn run(
    url: &str,
    pool: &[Value],
    clients: usize,
    requests: usize,
    fault_every: Option<usize>,
) -> Result<Run, String> {
    if pool.is_empty() {
        return Err("no requests to send (no session had a step the server serves)".into());
    }
    let next = std::sync::atomic::AtomicUsize::new(0);
    let started = Instant::now();
    let results: Vec<Result<Run, String>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients.max(1))
            .map(|_| {
                let next = &next;
                s.spawn(move || -> Result<Run, String> {
                    let mut c = Client::connect(url)?;
                    let mut r = Run {
                        faults: FAULTS.iter().map(|k| (*k, 0, 0)).collect(),
                        ..Run::default()
                    };
                    loop {
                        let k = next.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                        if k >= requests {
                            return Ok(r);
                        }
                        let req = &pool[k % pool.len()];
                        if let Some(n) = fault_every.filter(|&n| n > 0 && k % n == n - 1) {
                            let f = (k / n) % FAULTS.len();
                            r.faults[f].1 += 1;
                            r.faults[f].2 += fault(FAULTS[f], url, req) as usize;
                            continue;
                        }
                        let t = Instant::now();
                        match c.infer(req) {
                            Ok(reply) => {
                                r.latencies.push(t.elapsed().as_secs_f64());
                                match reply.get("refusal") {
                                    Some(Value::Nil) | None => r.served += 1,
                                    _ => r.refused += 1,
                                }
                            }
                            Err(_) => {
                                r.failed += 1;
                                // A fresh connection, as a robot would retry.
                                std::thread::sleep(Duration::from_millis(50));
                                c = Client::connect(url)?;
                            }
                        }
                    }
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err("a client thread panicked".into()))
            })
            .collect()
    });
    let mut all = Run {
        clients,
        faults: FAULTS.iter().map(|k| (*k, 0, 0)).collect(),
        ..Run::default()
    };
    for r in results {
        let r = r?;
        all.served += r.served;
        all.refused += r.refused;
        all.failed += r.failed;
        all.latencies.extend(r.latencies);
        for (a, b) in all.faults.iter_mut().zip(&r.faults) {
            a.1 += b.1;
            a.2 += b.2;
        }
    }
    all.wall = started.elapsed().as_secs_f64();
    all.latencies.sort_by(f64::total_cmp);
    Ok(all)
}

/// Peak resident memory of process `pid`, kB (Linux `VmHWM`).
pub fn peak_rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmHWM:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}
