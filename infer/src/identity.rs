//! Which of a new scene's instances are a step's object and placement,
//! when the scene has no labels (instances from geometry): the candidates
//! are compared with the library's demo clouds of that step on size and
//! colour, and the best pair wins unless a second one is nearly as good.
//!
//! Size is what a distractor of the object's own shape but another size
//! differs in, colour what a second mug of another colour does; both are
//! read in a way a part's turn on the table does not change: the spread
//! across the table (the two principal extents in the plane) and the
//! height, and the median colour. A scene lit otherwise than its demos
//! changes every part's colour by one gain, so a pair's colours are also
//! read against a demo's pair through that gain (`exposure_free_colour`).

use std::collections::BTreeMap;

use mp_library::{Phase, PointCloud};
use nalgebra::Matrix2;

use crate::policy::DemoBank;

/// A part's look: extents (two across the table, sorted, then the height;
/// metres) and median colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Look {
    pub extent: [f64; 3],
    pub colour: Option<[f64; 3]>,
}

impl Look {
    pub fn of(c: &PointCloud) -> Option<Look> {
        if c.len() < 3 {
            return None;
        }
        let n = c.len() as f64;
        let (mx, my) = c
            .points
            .iter()
            .fold((0.0, 0.0), |s, p| (s.0 + p[0] as f64, s.1 + p[1] as f64));
        let (mx, my) = (mx / n, my / n);
        let mut cov = Matrix2::zeros();
        for p in &c.points {
            let d = nalgebra::Vector2::new(p[0] as f64 - mx, p[1] as f64 - my);
            cov += d * d.transpose();
        }
        let eig = (cov / n).symmetric_eigen();
        // A uniform spread of width w has σ = w / √12.
        let mut across = [
            eig.eigenvalues[0].max(0.0).sqrt() * 12f64.sqrt(),
            eig.eigenvalues[1].max(0.0).sqrt() * 12f64.sqrt(),
        ];
        across.sort_by(|a, b| b.total_cmp(a));
        let mut z: Vec<f64> = c.points.iter().map(|p| p[2] as f64).collect();
        z.sort_by(f64::total_cmp);
        let q = |f: f64| z[((z.len() - 1) as f64 * f).round() as usize];
        let height = q(0.98) - q(0.02);
        let colour = c.colors.as_ref().filter(|k| !k.is_empty()).map(|k| {
            let mut out = [0.0; 3];
            for (ch, o) in out.iter_mut().enumerate() {
                let mut v: Vec<u8> = k.iter().map(|x| x[ch]).collect();
                v.sort_unstable();
                *o = v[v.len() / 2] as f64;
            }
            out
        });
        Some(Look {
            extent: [across[0], across[1], height],
            colour,
        })
    }

    /// How unlike `other` this is: [`Look::size_cost`] plus the colour
    /// distance as a share of full scale, counted twice.
    pub fn cost(&self, other: &Look) -> f64 {
        let colour = match (self.colour, other.colour) {
            (Some(a), Some(b)) => {
                ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt() / 255.0
            }
            _ => 0.0,
        };
        self.size_cost(other) + 2.0 * colour
    }

    /// The summed log ratios of the extents (floored at 1 cm, so a flat
    /// part's height does not dominate).
    pub fn size_cost(&self, other: &Look) -> f64 {
        (0..3)
            .map(|k| (self.extent[k].max(0.01) / other.extent[k].max(0.01)).ln().abs())
            .sum()
    }
}

/// Log colour, in which a camera's gain is a shift, offset by [`DARK`].
fn log_colour(c: [f64; 3]) -> [f64; 3] {
    c.map(|v| (v + DARK).ln())
}

/// Counts added to each channel before its log (of 255): a dark
/// channel's few counts of sensor noise would swing its log ratio by
/// tenths. The shift it reads is then a little short of the gain's (0.45
/// for 0.59 on a channel of 20), alike for both parts of a pair.
const DARK: f64 = 8.0;

/// How far a scene's exposure may stand from its demo's, per channel,
/// before it costs: ln 2.5, what auto exposure settles to between a dim
/// and a bright room. Per channel, so that a white balance settling anew
/// is an exposure too; the price is that a hue shift the object and the
/// placement share goes free (see `pair_up`).
const EXPOSURE_SLACK: f64 = 0.92;

/// How unlike a demo's object and placement (`demo`) a candidate pair
/// (`pair`) is in colour, read through the one exposure the pair's scene
/// had: each part's colour against its demo's, as log ratios per channel,
/// should differ by the same gain for both parts of a scene. The cost is
/// how far the two parts' ratios disagree, plus the common gain past
/// [`EXPOSURE_SLACK`]. `None` where a colour is missing.
///
/// Why: a scene recorded under another exposure than its demos (auto
/// exposure settling anew) moves every part's colour alike, and the
/// distance in RGB may then find a distractor nearer than the part (a
/// grey charger 1.8× brighter than its demo's, beside a teal toy). The
/// placement carries the same exposure as the object, so their ratios
/// take it out; a distractor of another colour does not move with it.
fn exposure_free_colour(pair: (&Look, &Look), demo: (&Look, &Look)) -> Option<f64> {
    let (lo, lp) = (log_colour(pair.0.colour?), log_colour(pair.1.colour?));
    let (d_o, d_p) = (log_colour(demo.0.colour?), log_colour(demo.1.colour?));
    let (mut disagree, mut past) = (0.0, 0.0);
    for k in 0..3 {
        let (ro, rp) = (lo[k] - d_o[k], lp[k] - d_p[k]);
        disagree += (ro - rp).powi(2);
        past += (0.5 * (ro + rp)).abs().max(EXPOSURE_SLACK) - EXPOSURE_SLACK;
    }
    Some(disagree.sqrt() + 2.0 * past)
}

/// The chosen instances of one step, and how sure the choice is.
#[derive(Clone, Debug, PartialEq)]
pub struct Choice {
    pub object: u32,
    pub placement: u32,
    /// The runner-up pair's cost minus the chosen pair's.
    pub margin: f64,
}

/// Why no pair was chosen.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ChoiceError {
    #[error("no demo of step {step} to tell the {object} and the {placement} by")]
    NoDemo {
        step: u32,
        object: String,
        placement: String,
    },
    #[error(
        "{found} instance(s) in view; the step needs two (or one, where its demos' object and placement were one)"
    )]
    TooFew { found: usize },
    #[error("cannot tell which is the {role}: instances {a} and {b} look alike (margin {margin:.3})")]
    Alike {
        role: String,
        a: u32,
        b: u32,
        margin: f64,
    },
}

/// Below this margin the two best pairs cannot be told apart.
pub const MIN_MARGIN: f64 = 0.08;

/// The demos' looks of a step: its object's (the pick samples' part b),
/// its placement's (the place samples' part a), and both of one demo
/// side by side, which share that demo's exposure.
struct DemoLooks {
    object: Vec<Look>,
    placement: Vec<Look>,
    pairs: Vec<(Look, Look)>,
}

fn demo_looks(
    bank: &DemoBank,
    task: &str,
    step: u32,
    object: &str,
    placement: &str,
) -> Result<DemoLooks, ChoiceError> {
    let (mut obj, mut pl) = (Vec::new(), Vec::new());
    for (phase, out, part_a) in [(Phase::Pick, &mut obj, false), (Phase::Place, &mut pl, true)] {
        let key = mp_library::key_for(phase, object, placement);
        for d in bank.by_key.get(&key).into_iter().flatten() {
            if d.sample.task != task || d.sample.step != step {
                continue;
            }
            let c = if part_a {
                &d.sample.part_a
            } else {
                &d.sample.part_b
            };
            out.extend(Look::of(c).map(|l| (d.sample.episode.as_str(), l)));
        }
    }
    if obj.is_empty() || pl.is_empty() {
        return Err(ChoiceError::NoDemo {
            step,
            object: object.to_owned(),
            placement: placement.to_owned(),
        });
    }
    let pairs = obj
        .iter()
        .filter_map(|(e, o)| pl.iter().find(|(f, _)| f == e).map(|(_, p)| (*o, *p)))
        .collect();
    Ok(DemoLooks {
        object: obj.into_iter().map(|(_, l)| l).collect(),
        placement: pl.into_iter().map(|(_, l)| l).collect(),
        pairs,
    })
}

/// The demos' looks of a step's object and placement as one part, where
/// the demo's placement holds its object: without masks a closed door and
/// its frame are one instance, and the demo's motion alone parts them,
/// keeping the instance as found for the placement (`mp_ingest::demos`).
/// A new scene shows them as one instance too, so the pair (i, i) is then
/// a candidate, compared with these looks. Parts that merely stand close
/// (a duck beside its tray) share no points and give none.
fn demo_union_looks(bank: &DemoBank, task: &str, step: u32, object: &str, placement: &str) -> Vec<Look> {
    let picks = bank
        .by_key
        .get(&mp_library::key_for(Phase::Pick, object, placement))
        .into_iter()
        .flatten();
    let places: Vec<_> = bank
        .by_key
        .get(&mp_library::key_for(Phase::Place, object, placement))
        .into_iter()
        .flatten()
        .collect();
    let mut out = Vec::new();
    for d in picks.filter(|d| d.sample.task == task && d.sample.step == step) {
        let Some(pl) = places
            .iter()
            .find(|p| p.sample.episode == d.sample.episode && p.sample.step == step)
        else {
            continue;
        };
        let (o, p) = (&d.sample.part_b, &pl.sample.part_a);
        if holds(p, o) {
            out.extend(Look::of(p));
        }
    }
    out
}

/// Whether nearly all of `part`'s points are points of `whole` (bit for
/// bit: the demo took both from one instance).
fn holds(whole: &PointCloud, part: &PointCloud) -> bool {
    let key = |p: &[f32; 3]| p.map(f32::to_bits);
    let set: std::collections::HashSet<[u32; 3]> = whole.points.iter().map(key).collect();
    let inside = part.points.iter().filter(|p| set.contains(&key(p))).count();
    !part.is_empty() && inside as f64 >= 0.9 * part.len() as f64
}

/// Chooses a step's object and placement among `instances`. `Err` says
/// why not: no demo to compare with, too few instances, or two pairs
/// alike (naming both).
pub fn choose(
    bank: &DemoBank,
    task: &str,
    step: u32,
    object: &str,
    placement: &str,
    instances: &BTreeMap<u32, PointCloud>,
) -> Result<Choice, ChoiceError> {
    let demos = demo_looks(bank, task, step, object, placement)?;
    let looks: Vec<(u32, Look)> = instances
        .iter()
        .filter_map(|(id, c)| Look::of(c).map(|l| (*id, l)))
        .collect();
    let unions = demo_union_looks(bank, task, step, object, placement);
    // One instance alone is not taken for both roles, however it looks:
    // with nothing to compare it with, the choice could not be refused.
    if looks.len() < 2 {
        return Err(ChoiceError::TooFew { found: looks.len() });
    }
    pair_up(&demos, &looks, &looks, &unions, object, placement)
}

/// The best (object, placement) pair of `objects` x `placements` by the
/// demos' looks, unless the runner-up is nearly as good. A pair (i, i) is
/// a candidate only where the demos' placement held their object
/// (`unions`).
fn pair_up(
    demos: &DemoLooks,
    objects: &[(u32, Look)],
    placements: &[(u32, Look)],
    unions: &[Look],
    object: &str,
    placement: &str,
) -> Result<Choice, ChoiceError> {
    let best_of = |l: &Look, demos: &[Look]| demos.iter().map(|d| l.cost(d)).fold(f64::INFINITY, f64::min);
    // Each part against the demos' as recorded, or the pair against one
    // demo's pair through the scene's own exposure, whichever is nearer.
    // The exposure reading lowers a wrong pair's cost too, where both its
    // parts differ from the demo's by one gain per channel: a second
    // object and placement, both dimmer than the first (or both of a
    // shared tint), come out alike and the step is refused. A gate on the
    // colours as recorded (read the exposure only where no pair looks like
    // the demos'), and one gain for the three channels, each lost a
    // stack-blocks episode on the own benchmark (docs/benchmarks.md #11).
    // Where the bank keeps a step's pick and place from different demos
    // (`--demos N`), no demo pair is left and the reading is off.
    let exposure_free = |lo: &Look, lp: &Look| {
        demos
            .pairs
            .iter()
            .filter_map(|(d_o, d_p)| {
                let colour = exposure_free_colour((lo, lp), (d_o, d_p))?;
                Some(lo.size_cost(d_o) + lp.size_cost(d_p) + colour)
            })
            .fold(f64::INFINITY, f64::min)
    };
    let mut pairs: Vec<(f64, u32, u32)> = Vec::new();
    for (o, lo) in objects {
        for (p, lp) in placements {
            if o != p {
                let as_recorded = best_of(lo, &demos.object) + best_of(lp, &demos.placement);
                pairs.push((as_recorded.min(exposure_free(lo, lp)), *o, *p));
            } else if !unions.is_empty() {
                // Two roles' worth of cost, as a pair of instances has.
                pairs.push((2.0 * best_of(lo, unions), *o, *o));
            }
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let Some(&(cost, o, p)) = pairs.first() else {
        return Err(ChoiceError::TooFew {
            found: objects.len().max(placements.len()),
        });
    };
    let runner = pairs.iter().find(|x| x.1 != o || x.2 != p);
    // Two instances each taken for both roles differ by twice their
    // looks' difference (see the pairs above): the margin is one role's.
    let both = |x: &(f64, u32, u32)| x.1 == x.2;
    let margin = runner.map_or(f64::INFINITY, |r| {
        let m = r.0 - cost;
        if both(&pairs[0]) && both(r) { m / 2.0 } else { m }
    });
    if let Some(r) = runner.filter(|_| margin < MIN_MARGIN) {
        let (role, a, b) = if r.1 != o {
            (object, o, r.1)
        } else {
            (placement, p, r.2)
        };
        return Err(ChoiceError::Alike {
            role: role.to_owned(),
            a,
            b,
            margin,
        });
    }
    Ok(Choice {
        object: o,
        placement: p,
        margin,
    })
}

/// A masked scene's instances of a step: its object and placement by
/// their labels, and where a label names several instances (a segmenter
/// that labels by class: two mugs, both "mug"), the one of each that
/// looks like the demos' (see [`choose`]), naming both when they cannot
/// be told apart.
#[derive(Clone, Debug, PartialEq)]
pub struct Named {
    pub object: u32,
    pub placement: u32,
    /// The look-alike choice, where a label was shared.
    pub choice: Option<Choice>,
}

/// Why a masked scene's step has no instances.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum NamedError {
    #[error("the {0} is not in view")]
    NotInView(String),
    #[error(transparent)]
    Choice(#[from] ChoiceError),
}

/// Finds a step's labelled object and placement among `instances` (an
/// instance of fewer than three points is not in view).
pub fn by_label(
    bank: &DemoBank,
    task: &str,
    step: u32,
    object: &str,
    placement: &str,
    labels: &BTreeMap<u32, String>,
    instances: &BTreeMap<u32, PointCloud>,
) -> Result<Named, NamedError> {
    let named = |name: &str| -> Vec<u32> {
        labels
            .iter()
            .filter(|(id, n)| *n == name && instances.get(id).is_some_and(|c| c.len() >= 3))
            .map(|(id, _)| *id)
            .collect()
    };
    let (objects, placements) = (named(object), named(placement));
    for (ids, name) in [(&objects, object), (&placements, placement)] {
        if ids.is_empty() {
            return Err(NamedError::NotInView(name.to_owned()));
        }
    }
    if let ([o], [p]) = (objects.as_slice(), placements.as_slice()) {
        return Ok(Named {
            object: *o,
            placement: *p,
            choice: None,
        });
    }
    let demos = demo_looks(bank, task, step, object, placement)?;
    let looks = |ids: &[u32]| -> Vec<(u32, Look)> {
        ids.iter()
            .filter_map(|id| Some((*id, Look::of(instances.get(id)?)?)))
            .collect()
    };
    let c = pair_up(
        &demos,
        &looks(&objects),
        &looks(&placements),
        &[],
        object,
        placement,
    )?;
    Ok(Named {
        object: c.object,
        placement: c.placement,
        choice: Some(c),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block(c: [f32; 3], half: [f32; 3], rgb: [u8; 3]) -> PointCloud {
        let mut pts = Vec::new();
        let s = 0.004;
        let n: Vec<i32> = half.iter().map(|h| (2.0 * h / s).round() as i32).collect();
        for i in 0..=n[0] {
            for j in 0..=n[1] {
                for k in 0..=n[2] {
                    pts.push([
                        c[0] - half[0] + i as f32 * s,
                        c[1] - half[1] + j as f32 * s,
                        c[2] - half[2] + k as f32 * s,
                    ]);
                }
            }
        }
        let mut p = PointCloud::from_points(pts);
        p.colors = Some(vec![rgb; p.len()]);
        p
    }

    #[test]
    fn a_look_ignores_a_turn_on_the_table() {
        let a = block([0.0, 0.0, 0.02], [0.04, 0.02, 0.02], [200, 20, 20]);
        let turned = a.transformed(&mp_library::Pose::from_parts(
            nalgebra::Translation3::new(0.3, -0.1, 0.0),
            nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 0.7),
        ));
        let (la, lt) = (Look::of(&a).expect("look"), Look::of(&turned).expect("look"));
        assert!(la.cost(&lt) < 0.05, "{la:?} {lt:?}");
        let bigger = block([0.0, 0.0, 0.03], [0.06, 0.03, 0.03], [200, 20, 20]);
        assert!(la.cost(&Look::of(&bigger).expect("look")) > 0.5);
        let blue = block([0.0, 0.0, 0.02], [0.04, 0.02, 0.02], [20, 20, 200]);
        assert!(la.cost(&Look::of(&blue).expect("look")) > 0.5);
    }

    fn look(c: [f32; 3], half: [f32; 3], rgb: [u8; 3]) -> Look {
        Look::of(&block(c, half, rgb)).expect("look")
    }

    fn exposed(rgb: [u8; 3], gain: f64) -> [u8; 3] {
        rgb.map(|v| (v as f64 * gain).round().min(255.0) as u8)
    }

    /// One demo's object and placement, as `demo_looks` gives them.
    fn one_demo(object: Look, placement: Look) -> DemoLooks {
        DemoLooks {
            object: vec![object],
            placement: vec![placement],
            pairs: vec![(object, placement)],
        }
    }

    /// The plug-charger case: a grey charger under 1.8× its demo's
    /// exposure is nearer in RGB to a teal toy of its size, yet the
    /// charger and its socket have moved by one gain, so the pair is
    /// chosen through it.
    #[test]
    fn a_scene_under_another_exposure_than_its_demo_is_chosen_through_it() {
        let (part, socket) = ([0.012, 0.012, 0.03], [0.04, 0.04, 0.02]);
        let (grey, tan) = ([73, 72, 73], [120, 110, 100]);
        let demos = one_demo(look([0.0; 3], part, grey), look([0.2, 0.0, 0.0], socket, tan));
        let charger = look([0.0, 0.1, 0.0], part, exposed(grey, 1.8));
        let teal = look([0.1, 0.1, 0.0], part, [26, 91, 81]);
        let scene = vec![
            (1, charger),
            (2, teal),
            (3, look([0.3, 0.1, 0.0], socket, exposed(tan, 1.8))),
        ];
        assert!(
            teal.cost(&demos.object[0]) < charger.cost(&demos.object[0]),
            "as recorded, the toy looks nearer"
        );
        let c = pair_up(&demos, &scene, &scene, &[], "charger", "socket").expect("a choice");
        assert_eq!((c.object, c.placement), (1, 3));
        assert!(c.margin > MIN_MARGIN, "{}", c.margin);
    }

    /// The other way round: one scene's exposure does not excuse a part of
    /// another colour. A grey mug beside the white one, the plate under the
    /// mugs' light (the demo's, or 0.6 of it), is not the demo's white mug.
    #[test]
    fn a_darker_look_alike_is_not_excused_as_an_exposure() {
        let (mug, plate) = ([0.04, 0.04, 0.05], [0.1, 0.1, 0.01]);
        let (white, blue) = ([230, 228, 225], [40, 60, 170]);
        let demos = one_demo(look([0.0; 3], mug, white), look([0.3, 0.0, 0.0], plate, blue));
        for gain in [1.0, 0.6] {
            let scene = vec![
                (1, look([0.0, 0.2, 0.0], mug, exposed([120, 119, 118], gain))),
                (2, look([0.1, 0.2, 0.0], mug, exposed(white, gain))),
                (3, look([0.3, 0.2, 0.0], plate, exposed(blue, gain))),
            ];
            let c = pair_up(&demos, &scene, &scene, &[], "mug", "plate").expect("a choice");
            assert_eq!((c.object, c.placement), (2, 3), "at a gain of {gain}");
            assert!(c.margin > MIN_MARGIN, "{}", c.margin);
        }
    }
}
