//! A uniform clock over streams recorded at their own rates.
//!
//! Learned policies train on frames at a fixed rate, while a recording's
//! cameras and joint states arrive when they arrive: at other rates, out
//! of step, with jitter and drops. The clock places a tick every `1/fps`
//! and takes each stream's latest message at or before the tick (never a
//! later one: a frame must not see its future). A stream whose latest
//! message is more than half a tick old at some tick has a gap there, and
//! that is an error naming the stream and the time, not a silent repeat.
//!
//! The ticks' phase is free: it is chosen, from the message times alone,
//! where every stream's frames are freshest, so cameras in step with the
//! clock are taken with no delay and a few milliseconds of jitter never
//! pushes a frame across a tick.

use crate::messages::Nanos;

/// The ticks' phase is searched in this many steps of a tick.
const PHASES: u64 = 16;

/// One stream's message times, sorted, under the name errors give it.
#[derive(Clone, Debug)]
pub struct Stream<'a> {
    pub name: String,
    pub stamps: &'a [Nanos],
}

/// The frames of one episode: `frames` ticks from `start`, `1/fps` apart.
#[derive(Clone, Debug, PartialEq)]
pub struct Clock {
    pub start: Nanos,
    pub fps: u32,
    pub frames: usize,
    /// Per stream (in the order given), per frame: the index of the
    /// message taken.
    pub taken: Vec<Vec<usize>>,
    /// The oldest message any stream contributed, in seconds.
    pub worst_delay: f64,
}

impl Clock {
    /// The time of frame `k`.
    pub fn tick(&self, k: usize) -> Nanos {
        self.start + offset(k, self.fps)
    }

    /// Frame `k`'s timestamp: exactly `k / fps`, as LeRobot checks it.
    pub fn timestamp(&self, k: usize) -> f64 {
        k as f64 / f64::from(self.fps)
    }

    /// The frame nearest to time `t` (clamped to the episode).
    pub fn nearest(&self, t: Nanos) -> usize {
        let rel = t.saturating_sub(self.start) as f64 * 1e-9;
        let k = (rel * f64::from(self.fps)).round() as usize;
        k.min(self.frames.saturating_sub(1))
    }
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ClockError {
    #[error("{stream}: no messages")]
    Empty { stream: String },
    #[error(
        "the streams do not overlap in time ({latest_start} starts at {start:.3} s, after {earliest_end} ends at {end:.3} s)"
    )]
    NoOverlap {
        latest_start: String,
        start: f64,
        earliest_end: String,
        end: f64,
    },
    #[error(
        "{stream}: no message within half a frame ({half_ms:.1} ms) at or before t = {at:.3} s (frame {frame}); the latest is {delay_ms:.1} ms older. The stream dropped frames there or runs slower than {fps} Hz: pass a lower --fps"
    )]
    Gap {
        stream: String,
        frame: usize,
        at: f64,
        delay_ms: f64,
        half_ms: f64,
        fps: u32,
    },
}

/// Nanoseconds from the first tick to tick `k` at `fps`.
fn offset(k: usize, fps: u32) -> Nanos {
    ((k as u128 * 1_000_000_000) / u128::from(fps)) as Nanos
}

/// A stream's rate in Hz, from its first and last message.
pub fn rate(stamps: &[Nanos]) -> Option<f64> {
    let (first, last) = (stamps.first()?, stamps.last()?);
    (last > first).then(|| (stamps.len() - 1) as f64 / ((last - first) as f64 * 1e-9))
}

/// Plans the clock at `fps` over `streams` (times relative to `origin` in
/// errors). Every stream is taken at or before each tick, at most half a
/// tick old.
pub fn plan(streams: &[Stream<'_>], fps: u32, origin: Nanos) -> Result<Clock, ClockError> {
    let rel = |t: Nanos| t.saturating_sub(origin) as f64 * 1e-9;
    let mut latest_start: Option<(Nanos, &str)> = None;
    let mut earliest_end: Option<(Nanos, &str)> = None;
    for s in streams {
        let (Some(&first), Some(&last)) = (s.stamps.first(), s.stamps.last()) else {
            return Err(ClockError::Empty {
                stream: s.name.clone(),
            });
        };
        if latest_start.is_none_or(|(t, _)| first > t) {
            latest_start = Some((first, &s.name));
        }
        if earliest_end.is_none_or(|(t, _)| last < t) {
            earliest_end = Some((last, &s.name));
        }
    }
    let (Some((base, first_name)), Some((end, last_name))) = (latest_start, earliest_end) else {
        return Err(ClockError::Empty {
            stream: "(no streams)".into(),
        });
    };
    let fps = fps.max(1);
    let period = offset(1, fps);
    let half = period / 2;
    // A tick later than this would take some stream's last message more
    // than half a tick old.
    let stop = end + half;
    if base > stop {
        return Err(ClockError::NoOverlap {
            latest_start: first_name.to_owned(),
            start: rel(base),
            earliest_end: last_name.to_owned(),
            end: rel(end),
        });
    }
    let mut best: Option<(Nanos, Clock)> = None;
    let mut first_error = None;
    for j in 0..PHASES {
        let start = base + period * j / PHASES;
        if start > stop {
            break;
        }
        let frames = ((stop - start) as u128 * u128::from(fps) / 1_000_000_000) as usize + 1;
        match place(streams, start, fps, frames, half, &rel) {
            Ok((taken, worst)) => {
                if best.as_ref().is_none_or(|(w, _)| worst < *w) {
                    let clock = Clock {
                        start,
                        fps,
                        frames,
                        taken,
                        worst_delay: worst as f64 * 1e-9,
                    };
                    best = Some((worst, clock));
                }
            }
            Err(e) => {
                first_error.get_or_insert(e);
            }
        }
    }
    match (best, first_error) {
        (Some((_, clock)), _) => Ok(clock),
        (None, Some(e)) => Err(e),
        (None, None) => unreachable!("the phase search tries at least the first phase"),
    }
}

/// Each stream's message at or before each tick; the largest delay.
fn place(
    streams: &[Stream<'_>],
    start: Nanos,
    fps: u32,
    frames: usize,
    half: Nanos,
    rel: &dyn Fn(Nanos) -> f64,
) -> Result<(Vec<Vec<usize>>, Nanos), ClockError> {
    let mut worst = 0;
    let mut taken = Vec::with_capacity(streams.len());
    for s in streams {
        let mut idx = Vec::with_capacity(frames);
        let mut i = 0usize;
        for k in 0..frames {
            let t = start + offset(k, fps);
            while i + 1 < s.stamps.len() && s.stamps[i + 1] <= t {
                i += 1;
            }
            let at = s.stamps[i];
            if at > t || t - at > half {
                return Err(ClockError::Gap {
                    stream: s.name.clone(),
                    frame: k,
                    at: rel(t),
                    delay_ms: if at > t {
                        f64::INFINITY
                    } else {
                        (t - at) as f64 * 1e-6
                    },
                    half_ms: half as f64 * 1e-6,
                    fps,
                });
            }
            worst = worst.max(t - at);
            idx.push(i);
        }
        taken.push(idx);
    }
    Ok((taken, worst))
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Nanos = 1_000_000;

    fn every(start: Nanos, period: Nanos, n: usize) -> Vec<Nanos> {
        (0..n as u64).map(|k| start + k * period).collect()
    }

    fn stream<'a>(name: &str, stamps: &'a [Nanos]) -> Stream<'a> {
        Stream {
            name: name.into(),
            stamps,
        }
    }

    #[test]
    fn cameras_in_step_are_taken_with_no_delay_and_timestamps_are_exact() {
        let a = every(1_000 * MS, 200 * MS, 50);
        let b = every(1_000 * MS, 200 * MS, 50);
        let c = plan(&[stream("a", &a), stream("b", &b)], 5, 0).unwrap();
        assert_eq!(c.frames, 50);
        assert_eq!(c.worst_delay, 0.0);
        assert_eq!(c.taken[0], (0..50).collect::<Vec<_>>());
        assert_eq!(c.timestamp(7), 7.0 / 5.0);
        assert_eq!(c.tick(7), 1_000 * MS + 7 * 200 * MS);
    }

    #[test]
    fn jitter_and_a_faster_stream_never_take_a_later_message() {
        // A 5 Hz camera jittering by ±3 ms, a 30 Hz joint stream out of step.
        let cam: Vec<Nanos> = (0..40u64)
            .map(|k| {
                500 * MS + k * 200 * MS + [0, 3, 0, 0][k as usize % 4] * MS
                    - [0, 0, 3, 0][k as usize % 4] * MS
            })
            .collect();
        let joints = every(487 * MS, 33 * MS, 250);
        let streams = [stream("cam", &cam), stream("joints", &joints)];
        let c = plan(&streams, 5, 0).unwrap();
        for (s, taken) in streams.iter().zip(&c.taken) {
            for (k, &i) in taken.iter().enumerate() {
                let t = c.tick(k);
                assert!(s.stamps[i] <= t, "{} frame {k} took a later message", s.name);
                assert!(t - s.stamps[i] <= 100 * MS);
                // The latest such message, not an older one.
                assert!(i + 1 == s.stamps.len() || s.stamps[i + 1] > t);
            }
        }
        // The phase search keeps the jittered camera clear of the ticks.
        assert!(c.worst_delay < 0.05, "{}", c.worst_delay);
    }

    #[test]
    fn a_dropped_stretch_is_an_error_naming_the_stream_and_time() {
        let mut cam = every(0, 200 * MS, 50);
        cam.retain(|&t| !(3_000 * MS..3_700 * MS).contains(&t));
        let joints = every(0, 10 * MS, 1000);
        let e = plan(
            &[stream("joints", &joints), stream("/front/color/image_raw", &cam)],
            5,
            0,
        )
        .unwrap_err();
        match &e {
            ClockError::Gap { stream, at, .. } => {
                assert_eq!(stream, "/front/color/image_raw");
                assert!((3.0..3.8).contains(at), "{at}");
            }
            other => panic!("{other:?}"),
        }
        assert!(e.to_string().contains("lower --fps"), "{e}");
        // At a rate the gap fits in, the same streams plan.
        assert!(plan(&[stream("joints", &joints), stream("cam", &cam)], 1, 0).is_ok());
    }

    #[test]
    fn streams_that_never_overlap_or_are_empty_are_refused() {
        let a = every(0, 100 * MS, 10);
        let b = every(5_000 * MS, 100 * MS, 10);
        assert!(matches!(
            plan(&[stream("a", &a), stream("b", &b)], 10, 0),
            Err(ClockError::NoOverlap { .. })
        ));
        assert!(matches!(
            plan(&[stream("a", &a), stream("none", &[])], 10, 0),
            Err(ClockError::Empty { .. })
        ));
        assert_eq!(rate(&a).map(|r| r.round()), Some(10.0));
    }
}
